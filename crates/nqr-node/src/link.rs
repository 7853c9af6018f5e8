//! Opening a Zenoh session from a robot's `[network]` settings.
//!
//! Robots must start and keep running while the farm network or its routers are
//! down: connecting never fails the start-up, and lost connections are retried
//! every few seconds (Zenoh does the retrying; the daemons re-announce).

use crate::config::NetworkConfig;
use nqr_core::{Error, Result};

fn set(c: &mut zenoh::Config, key: &str, json: &str) -> Result<()> {
    c.insert_json5(key, json).map_err(|e| Error::ConfigValue {
        key: format!("network ({key})"),
        message: e.to_string(),
    })
}

/// The Zenoh configuration of `net`: mode, explicit endpoints, multicast scouting as set.
pub fn zenoh_config(net: &NetworkConfig) -> Result<zenoh::Config> {
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
    let mut c = zenoh::Config::default();
    set(&mut c, "mode", &format!("{:?}", net.mode))?;
    set(&mut c, "connect/endpoints", &list(&net.connect))?;
    set(&mut c, "listen/endpoints", &list(&net.listen))?;
    set(
        &mut c,
        "scouting/multicast/enabled",
        if net.multicast_scouting {
            "true"
        } else {
            "false"
        },
    )?;
    set(
        &mut c,
        "transport/link/rx/max_message_size",
        &net.max_message_bytes.to_string(),
    )?;
    if let Some(pw) = net.password()? {
        let user = net.user.as_deref().ok_or_else(|| Error::ConfigValue {
            key: "network.password_file".into(),
            message: "a password needs a user (the robot's name)".into(),
        })?;
        set(
            &mut c,
            "transport/auth/usrpwd/user",
            &serde_json::to_string(user).expect("a string"),
        )?;
        set(
            &mut c,
            "transport/auth/usrpwd/password",
            &serde_json::to_string(&pw).expect("a string"),
        )?;
    }
    // Start without the router and keep retrying it; never exit because it is away.
    set(&mut c, "connect/timeout_ms", "0")?;
    set(&mut c, "connect/exit_on_failure", "false")?;
    set(
        &mut c,
        "connect/retry",
        "{period_init_ms: 500, period_max_ms: 2000, period_increase_factor: 2}",
    )?;
    Ok(c)
}

/// Open a session, retrying every few seconds while no router answers (a robot that
/// boots before the network, or while its router restarts); logs each failure.
pub async fn open_retrying(net: &NetworkConfig) -> Result<zenoh::Session> {
    let mut wait = std::time::Duration::from_millis(500);
    loop {
        match zenoh::open(zenoh_config(net)?).await {
            Ok(s) => return Ok(s),
            Err(e) => {
                tracing::warn!(endpoints = ?net.connect, "no router yet ({e}); retrying in {wait:?}");
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(std::time::Duration::from_secs(5));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_transport_refuses_messages_over_the_configured_size() {
        let net = NetworkConfig {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            ..Default::default()
        };
        let c = zenoh_config(&net).unwrap();
        let got = c.get_json("transport/link/rx/max_message_size").unwrap();
        assert_eq!(got, (4 << 20).to_string());
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    }
}
