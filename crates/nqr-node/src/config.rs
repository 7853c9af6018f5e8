//! Configuration files: TOML read into typed structs, with errors that name the file
//! and the key, and the network settings every daemon shares.
//!
//! Order of precedence (done by each binary): file, then environment, then flags.

use std::path::Path;

use serde::{Deserialize, Serialize, de::DeserializeOwned};

use nqr_core::{Error, Result};

/// Read a TOML file into `T`; unknown keys are errors (a typo must not be ignored).
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_toml(&text).map_err(|message| Error::Config {
        path: path.to_path_buf(),
        message,
    })
}

/// Parse TOML text; the error string carries toml's line, column and key.
pub fn parse_toml<T: DeserializeOwned>(text: &str) -> Result<T, String> {
    toml::from_str(text).map_err(|e| e.to_string().trim_end().to_string())
}

/// How a daemon joins the Zenoh network (the fields of zenoh's own config).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    /// "client" towards routers (production), "peer" for tests on loopback.
    #[serde(default = "default_mode")]
    pub mode: String,
    /// Router or peer endpoints, e.g. "tcp/10.0.0.2:7447".
    #[serde(default)]
    pub connect: Vec<String>,
    /// Where a peer listens. Must be explicit: zenoh's default listens on every interface.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Multicast discovery; off unless the farm network is known to carry it.
    #[serde(default)]
    pub multicast_scouting: bool,
    /// Largest message Zenoh reassembles; anything larger is dropped by the transport
    /// (zenoh's own default is 1 GiB, a memory bomb from any peer).
    #[serde(default = "default_max_message_bytes")]
    pub max_message_bytes: usize,
    /// The robot's Zenoh password, in a file (`nqr-seeder credentials`; docs/deploy.md,
    /// "Credentials and access"). A relative path is under systemd's
    /// `$CREDENTIALS_DIRECTORY` (`LoadCredential=`). Unset: the robot does not
    /// authenticate, and only an open router (tests, the demo) takes it.
    #[serde(default)]
    pub password_file: Option<std::path::PathBuf>,
    /// The Zenoh user: always the robot's name (the daemons set it; not configurable).
    #[serde(skip_deserializing, skip_serializing_if = "Option::is_none")]
    pub user: Option<String>,
}

/// A reply of `protocol::MAX_CODES` 128-float codes in f32 is 2.1 MB: twice that.
fn default_max_message_bytes() -> usize {
    4 << 20
}

fn default_mode() -> String {
    "client".into()
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            mode: default_mode(),
            connect: Vec::new(),
            listen: Vec::new(),
            multicast_scouting: false,
            max_message_bytes: default_max_message_bytes(),
            password_file: None,
            user: None,
        }
    }
}

impl NetworkConfig {
    /// The password file's path: a relative one under `$CREDENTIALS_DIRECTORY`.
    pub fn password_path(&self) -> Result<Option<std::path::PathBuf>> {
        let Some(p) = &self.password_file else {
            return Ok(None);
        };
        if p.is_absolute() {
            return Ok(Some(p.clone()));
        }
        match std::env::var_os("CREDENTIALS_DIRECTORY") {
            Some(d) => Ok(Some(std::path::Path::new(&d).join(p))),
            None => Err(Error::ConfigValue {
                key: "network.password_file".into(),
                message: format!(
                    "{} is relative, and $CREDENTIALS_DIRECTORY is not set (systemd's LoadCredential=)",
                    p.display()
                ),
            }),
        }
    }

    /// The password, read from its file (trimmed); None without a password file.
    pub fn password(&self) -> Result<Option<String>> {
        let Some(path) = self.password_path()? else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(&path).map_err(|e| Error::ConfigValue {
            key: "network.password_file".into(),
            message: format!("{}: {e}", path.display()),
        })?;
        let pw = text.trim().to_string();
        if pw.is_empty() || pw.contains(['\n', '\r']) {
            return Err(Error::ConfigValue {
                key: "network.password_file".into(),
                message: format!("{}: expected one line, the password", path.display()),
            });
        }
        Ok(Some(pw))
    }

    /// Reject settings that cannot work, naming the key under `section`.
    pub fn validate(&self, section: &str) -> Result<()> {
        let key = |k: &str| format!("{section}.{k}");
        if !matches!(self.mode.as_str(), "client" | "peer" | "router") {
            return Err(Error::ConfigValue {
                key: key("mode"),
                message: format!("{:?} is not one of client, peer, router", self.mode),
            });
        }
        for (k, list) in [("connect", &self.connect), ("listen", &self.listen)] {
            for e in list {
                check_endpoint(e).map_err(|message| Error::ConfigValue {
                    key: key(k),
                    message,
                })?;
            }
        }
        if self.mode == "client" && self.connect.is_empty() && !self.multicast_scouting {
            return Err(Error::ConfigValue {
                key: key("connect"),
                message:
                    "a client needs at least one router endpoint (or multicast_scouting = true)"
                        .into(),
            });
        }
        if !(1 << 16..=1 << 30).contains(&self.max_message_bytes) {
            return Err(Error::ConfigValue {
                key: key("max_message_bytes"),
                message: format!("{} is not between 64 KiB and 1 GiB", self.max_message_bytes),
            });
        }
        if self.mode != "client" && self.listen.is_empty() {
            return Err(Error::ConfigValue {
                key: key("listen"),
                message: format!("a {} must list its listen endpoints explicitly", self.mode),
            });
        }
        Ok(())
    }
}

/// An endpoint is `proto/host:port` with a known protocol and a numeric port.
pub fn check_endpoint(e: &str) -> Result<(), String> {
    let (proto, addr) = e
        .split_once('/')
        .ok_or_else(|| format!("{e:?}: expected proto/host:port"))?;
    // The daemons are built with Zenoh's TCP transport only: refuse what cannot connect.
    if proto != "tcp" {
        return Err(format!(
            "{e:?}: protocol {proto:?}; these daemons speak tcp only"
        ));
    }
    let (host, port) = addr
        .rsplit_once(':')
        .ok_or_else(|| format!("{e:?}: missing :port"))?;
    if host.is_empty() {
        return Err(format!("{e:?}: missing host"));
    }
    port.parse::<u16>()
        .map_err(|_| format!("{e:?}: port {port:?} is not a number 0-65535"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peer_on_loopback_is_valid() {
        let n = NetworkConfig {
            mode: "peer".into(),
            listen: vec!["tcp/127.0.0.1:17447".into()],
            ..Default::default()
        };
        n.validate("network").unwrap();
    }

    #[test]
    fn endpoints_this_build_cannot_use_and_huge_messages_are_refused() {
        for e in ["tls/10.0.0.2:7447", "quic/h:1", "udp/h:1"] {
            let n = NetworkConfig {
                connect: vec![e.into()],
                ..Default::default()
            };
            let msg = n.validate("network").unwrap_err().to_string();
            assert!(msg.contains("tcp only"), "{msg}");
        }
        let n = NetworkConfig {
            connect: vec!["tcp/10.0.0.2:7447".into()],
            max_message_bytes: 2 << 30,
            ..Default::default()
        };
        let msg = n.validate("network").unwrap_err().to_string();
        assert!(msg.contains("network.max_message_bytes"), "{msg}");
    }

    #[test]
    fn peer_without_listen_endpoints_is_rejected_naming_the_key() {
        let n = NetworkConfig {
            mode: "peer".into(),
            ..Default::default()
        };
        let e = n.validate("network").unwrap_err().to_string();
        assert!(e.contains("network.listen"), "{e}");
    }

    #[test]
    fn client_needs_a_router() {
        let e = NetworkConfig::default()
            .validate("network")
            .unwrap_err()
            .to_string();
        assert!(e.contains("network.connect"), "{e}");
    }

    #[test]
    fn malformed_endpoints_are_rejected() {
        for bad in [
            "127.0.0.1:7447",
            "tcp/127.0.0.1",
            "tcp/:7447",
            "ftp/a:1",
            "tcp/a:99999",
        ] {
            assert!(check_endpoint(bad).is_err(), "{bad}");
        }
        check_endpoint("tcp/[::1]:7447").unwrap();
    }

    #[test]
    fn unknown_key_is_an_error_with_its_name() {
        let e =
            parse_toml::<NetworkConfig>("mode = \"peer\"\nlisten_endpoints = []\n").unwrap_err();
        assert!(e.contains("listen_endpoints"), "{e}");
    }
}

/// A robot name as used in dataset paths and network keys: 1-32 of [A-Za-z0-9_-].
pub fn check_robot_name(key: &str, name: &str) -> Result<()> {
    if nqr_core::protocol::is_robot_name(name) {
        Ok(())
    } else {
        Err(Error::ConfigValue {
            key: key.into(),
            message: format!("{name:?} must be 1-32 characters of A-Z, a-z, 0-9, '_' or '-'"),
        })
    }
}

#[cfg(test)]
mod name_tests {
    use super::check_robot_name;

    #[test]
    fn robot_names_cannot_carry_key_expression_syntax() {
        check_robot_name("bench", "G042").unwrap();
        for bad in ["", "G/042", "a*", "G 1", &"x".repeat(33)] {
            assert!(check_robot_name("bench", bad).is_err(), "{bad:?}");
        }
    }
}
