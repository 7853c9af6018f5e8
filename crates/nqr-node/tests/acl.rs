//! The router configuration of `nqr_node::acl` run by Zenoh itself, on loopback: no
//! session without a password, and a grower's password speaks only for that grower.

use std::time::Duration;

use nqr_node::acl::{Role, router_config};

fn client(port: u16, login: Option<(&str, &str)>) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut c, "mode", "\"client\"".into());
    set(
        &mut c,
        "connect/endpoints",
        format!("[\"tcp/127.0.0.1:{port}\"]"),
    );
    set(&mut c, "scouting/multicast/enabled", "false".into());
    if let Some((user, pw)) = login {
        set(&mut c, "transport/auth/usrpwd/user", format!("\"{user}\""));
        set(
            &mut c,
            "transport/auth/usrpwd/password",
            format!("\"{pw}\""),
        );
    }
    c
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nothing_gets_in_without_a_password_and_a_grower_speaks_only_for_itself() {
    let dir = tempfile::tempdir().unwrap();
    let users = dir.path().join("users");
    std::fs::write(&users, "G001:pw-g1\nG007:pw-g7\nS00:pw-s0\n").unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let robots = [
        ("G001".to_string(), Role::Grower),
        ("G007".to_string(), Role::Grower),
        ("S00".to_string(), Role::Seeder),
    ];
    let cfg = router_config(&[format!("tcp/127.0.0.1:{port}")], &users, &robots, 4 << 20).unwrap();
    let router = zenoh::open(zenoh::Config::from_json5(&cfg.to_string()).unwrap())
        .await
        .unwrap();

    assert!(
        zenoh::open(client(port, None)).await.is_err(),
        "no password"
    );
    assert!(
        zenoh::open(client(port, Some(("G001", "pw-g7"))))
            .await
            .is_err(),
        "another robot's password"
    );

    let seeder = zenoh::open(client(port, Some(("S00", "pw-s0"))))
        .await
        .unwrap();
    let heard = seeder
        .declare_subscriber("nqr/v1/announce/*")
        .await
        .unwrap();
    let grower = zenoh::open(client(port, Some(("G001", "pw-g1"))))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    grower
        .put("nqr/v1/announce/G007", "pretending")
        .await
        .unwrap();
    grower.put("nqr/v1/announce/G001", "own").await.unwrap();
    let got = tokio::time::timeout(Duration::from_secs(5), heard.recv_async())
        .await
        .expect("the grower's own announcement")
        .unwrap();
    assert_eq!(got.key_expr().as_str(), "nqr/v1/announce/G001");
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(
        heard.try_recv().unwrap().is_none(),
        "heard the one for G007"
    );
    for s in [grower, seeder, router] {
        s.close().await.unwrap();
    }
}
