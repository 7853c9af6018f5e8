//! Who may say what on the farm's Zenoh network: the router's configuration with
//! user/password authentication and an access-control policy derived from the robots'
//! roles (docs/deploy.md, "Credentials and access"). The same file serves the project's
//! `nqr-seeder router --config` and the official `zenohd -c`.
//!
//! Every rule is written from the router's side: `ingress` is what a robot sends into
//! the router, `egress` what the router delivers to it. Anything not allowed is denied.

use std::path::Path;

use serde_json::{Value, json};

use nqr_core::protocol::{PREFIX, is_robot_name};
use nqr_core::{Error, Result};

/// What a robot is on the farm network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Puts its own announcements, codes and growth; serves its own queryables.
    Grower,
    /// Hears every grower, asks any of them, puts and serves its own decisions.
    Seeder,
    /// Reads decisions only (a farm dashboard).
    Observer,
}

impl Role {
    pub fn parse(s: &str) -> Result<Self> {
        Ok(match s {
            "grower" => Role::Grower,
            "seeder" => Role::Seeder,
            "observer" => Role::Observer,
            _ => {
                return Err(Error::ConfigValue {
                    key: "role".into(),
                    message: format!("{s:?} is not grower, seeder or observer"),
                });
            }
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Role::Grower => "grower",
            Role::Seeder => "seeder",
            Role::Observer => "observer",
        }
    }
}

fn rule(id: String, messages: &[&str], flow: &str, keys: Vec<String>) -> Value {
    json!({"id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys})
}

/// The rules of one robot (ids prefixed with its name).
fn rules(name: &str, role: Role) -> Vec<Value> {
    let own = |kinds: &[&str]| -> Vec<String> {
        kinds
            .iter()
            .map(|k| format!("{PREFIX}/{k}/{name}"))
            .collect()
    };
    let all = |kinds: &[&str]| -> Vec<String> {
        kinds.iter().map(|k| format!("{PREFIX}/{k}/*")).collect()
    };
    let r =
        |n: &str, m: &[&str], flow: &str, k: Vec<String>| rule(format!("{name}-{n}"), m, flow, k);
    match role {
        Role::Grower => vec![
            r(
                "put",
                &["put"],
                "ingress",
                own(&["announce", "codes", "growth"]),
            ),
            r(
                "serve",
                &["declare_queryable", "reply"],
                "ingress",
                own(&["announce", "request", "growth"]),
            ),
            // A seeder's catch-up asks every grower at once (`announce/*`).
            r(
                "asked",
                &["query"],
                "egress",
                [own(&["announce", "request", "growth"]), all(&["announce"])].concat(),
            ),
        ],
        Role::Seeder => {
            let heard = all(&["announce", "codes", "growth"]);
            let asked = all(&["announce", "request", "growth"]);
            let decisions = vec![format!("{PREFIX}/decision/{name}/**")];
            vec![
                r("listen", &["declare_subscriber"], "ingress", heard.clone()),
                r("hear", &["put"], "egress", heard),
                r("ask", &["query"], "ingress", asked.clone()),
                r("answers", &["reply"], "egress", asked),
                r(
                    "decide",
                    &["put", "declare_queryable", "reply"],
                    "ingress",
                    decisions.clone(),
                ),
                // Observers ask every seeder at once (`decision/**`).
                r(
                    "asked",
                    &["query"],
                    "egress",
                    [decisions, vec![format!("{PREFIX}/decision/**")]].concat(),
                ),
            ]
        }
        Role::Observer => {
            let decisions = vec![format!("{PREFIX}/decision/**")];
            vec![
                r(
                    "read",
                    &["declare_subscriber", "query"],
                    "ingress",
                    decisions.clone(),
                ),
                r("get", &["put", "reply"], "egress", decisions),
            ]
        }
    }
}

/// The router's Zenoh configuration (JSON5 is a superset of this JSON): listen on
/// `listen`, no multicast, every session authenticated against `users` (a
/// `name:password` dictionary), and each robot allowed only what its role needs.
pub fn router_config(
    listen: &[String],
    users: &Path,
    robots: &[(String, Role)],
    max_message_bytes: usize,
) -> Result<Value> {
    let (mut all_rules, mut subjects, mut policies) = (vec![], vec![], vec![]);
    for (name, role) in robots {
        if !is_robot_name(name) {
            return Err(Error::ConfigValue {
                key: "robot".into(),
                message: format!("{name:?} is not a robot name (1-32 of A-Z a-z 0-9 _ -)"),
            });
        }
        let rs = rules(name, *role);
        let ids: Vec<Value> = rs.iter().map(|r| r["id"].clone()).collect();
        all_rules.extend(rs);
        subjects.push(json!({"id": name, "usernames": [name]}));
        policies.push(json!({"id": name, "rules": ids, "subjects": [name]}));
    }
    Ok(json!({
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": false}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": users}},
            "link": {"rx": {"max_message_size": max_message_bytes}},
        },
        "access_control": {
            "enabled": true,
            "default_permission": "deny",
            "rules": all_rules,
            "subjects": subjects,
            "policies": policies,
        },
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys_allowed(cfg: &Value, name: &str, message: &str, flow: &str) -> Vec<String> {
        cfg["access_control"]["rules"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["id"].as_str().unwrap().starts_with(&format!("{name}-")))
            .filter(|r| {
                r["messages"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|m| m == message)
            })
            .filter(|r| r["flows"][0] == flow)
            .flat_map(|r| r["key_exprs"].as_array().unwrap().clone())
            .map(|k| k.as_str().unwrap().to_string())
            .collect()
    }

    #[test]
    fn a_grower_puts_only_under_its_own_keys_and_a_seeder_decides_only_its_own() {
        let robots = vec![
            ("G001".to_string(), Role::Grower),
            ("S00".to_string(), Role::Seeder),
        ];
        let cfg = router_config(
            &["tcp/0.0.0.0:7447".into()],
            Path::new("/etc/nqr/zenoh/users"),
            &robots,
            4 << 20,
        )
        .unwrap();
        let mut puts = keys_allowed(&cfg, "G001", "put", "ingress");
        puts.sort();
        assert_eq!(
            puts,
            [
                "nqr/v1/announce/G001",
                "nqr/v1/codes/G001",
                "nqr/v1/growth/G001"
            ]
        );
        assert!(keys_allowed(&cfg, "G001", "declare_subscriber", "ingress").is_empty());
        assert_eq!(
            keys_allowed(&cfg, "S00", "put", "ingress"),
            ["nqr/v1/decision/S00/**"]
        );
        assert_eq!(cfg["access_control"]["default_permission"], "deny");
        assert_eq!(
            cfg["transport"]["auth"]["usrpwd"]["dictionary_file"],
            "/etc/nqr/zenoh/users"
        );
        assert_eq!(
            cfg["access_control"]["policies"][0]["subjects"],
            json!(["G001"])
        );
        // Every rule a policy names exists.
        let ids: Vec<&Value> = cfg["access_control"]["rules"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| &r["id"])
            .collect();
        for p in cfg["access_control"]["policies"].as_array().unwrap() {
            for r in p["rules"].as_array().unwrap() {
                assert!(ids.contains(&r), "{r}");
            }
        }
        // The file is a Zenoh configuration.
        zenoh::Config::from_json5(&cfg.to_string()).unwrap();
    }

    #[test]
    fn a_name_that_is_no_robot_name_is_refused() {
        let robots = vec![("**".to_string(), Role::Grower)];
        assert!(router_config(&[], Path::new("u"), &robots, 1 << 20).is_err());
        assert!(Role::parse("admin").is_err());
    }
}
