//! `nqr-seeder credentials`: the farm's robot credentials and the router configuration
//! that enforces them (docs/deploy.md, "Credentials and access").
//!
//! One directory holds everything, readable by its owner only:
//! - `robots`: one `NAME ROLE` line per robot (grower, seeder, observer);
//! - `users`: Zenoh's user/password dictionary (`NAME:PASSWORD` lines);
//! - `NAME.password`: the robot's password, to install as its systemd credential;
//! - `listen`: the router's endpoints, one a line;
//! - `router.json5`: the router's configuration (`zenohd -c` or `nqr-seeder router --config`),
//!   rewritten after every change.

use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use anyhow::Context;
use nqr_node::acl::{self, Role};

/// Write a file only its owner can read (the directory may be shared with backups).
fn write_private(path: &Path, text: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .with_context(|| format!("{}", tmp.display()))?;
    f.write_all(text.as_bytes())
        .and_then(|_| f.sync_all())
        .with_context(|| format!("{}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}", path.display()))
}

/// 24 random bytes from the kernel, as hex: 192 bits, no character Zenoh's dictionary
/// format would trip on.
fn new_password() -> anyhow::Result<String> {
    let mut b = [0u8; 24];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .context("/dev/urandom")?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

pub struct Credentials {
    dir: PathBuf,
}

impl Credentials {
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }

    fn read_lines(&self, name: &str) -> anyhow::Result<Vec<String>> {
        let p = self.dir.join(name);
        match std::fs::read_to_string(&p) {
            Ok(t) => Ok(t
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(vec![]),
            Err(e) => Err(e).with_context(|| format!("{}", p.display())),
        }
    }

    /// The robots and their roles, as listed.
    pub fn robots(&self) -> anyhow::Result<Vec<(String, Role)>> {
        self.read_lines("robots")?
            .iter()
            .map(|l| {
                let (name, role) = l.split_once(' ').with_context(|| {
                    format!(
                        "{}: {l:?} is not NAME ROLE",
                        self.dir.join("robots").display()
                    )
                })?;
                Ok((name.to_string(), Role::parse(role.trim())?))
            })
            .collect()
    }

    /// Start a farm's credentials: the router's endpoints.
    pub fn init(&self, listen: &[String]) -> anyhow::Result<String> {
        std::fs::create_dir_all(&self.dir).with_context(|| format!("{}", self.dir.display()))?;
        for e in listen {
            nqr_node::config::check_endpoint(e).map_err(|m| anyhow::anyhow!("--listen: {m}"))?;
        }
        write_private(&self.dir.join("listen"), &(listen.join("\n") + "\n"))?;
        self.write_router()?;
        Ok(format!(
            "credentials in {}: add robots with `nqr-seeder credentials --dir {} add NAME --role grower`",
            self.dir.display(),
            self.dir.display()
        ))
    }

    /// Add a robot, or give one a new password (rotation): its old password stops
    /// working when the router reloads its configuration.
    pub fn add(&self, name: &str, role: Option<Role>) -> anyhow::Result<String> {
        let mut robots = self.robots()?;
        let role = match (role, robots.iter().find(|r| r.0 == name)) {
            (Some(r), _) => r,
            (None, Some((_, r))) => *r,
            (None, None) => anyhow::bail!("{name} is not listed yet: give its --role"),
        };
        robots.retain(|r| r.0 != name);
        robots.push((name.to_string(), role));
        // Checked here, before anything is written.
        acl::router_config(&[], Path::new("users"), &robots, 1 << 20)?;
        let pw = new_password()?;
        let mut users: Vec<String> = self
            .read_lines("users")?
            .into_iter()
            .filter(|l| l.split_once(':').map(|(u, _)| u) != Some(name))
            .collect();
        users.push(format!("{name}:{pw}"));
        write_private(
            &self.dir.join(format!("{name}.password")),
            &format!("{pw}\n"),
        )?;
        write_private(&self.dir.join("users"), &(users.join("\n") + "\n"))?;
        self.write_robots(&robots)?;
        self.write_router()?;
        Ok(format!(
            "{name} ({}): password in {}; install it on the robot as /etc/nqr/zenoh-password, \
             then restart the router (docs/deploy.md)",
            role.name(),
            self.dir.join(format!("{name}.password")).display()
        ))
    }

    /// Take a robot off the network.
    pub fn remove(&self, name: &str) -> anyhow::Result<String> {
        let mut robots = self.robots()?;
        let before = robots.len();
        robots.retain(|r| r.0 != name);
        anyhow::ensure!(robots.len() < before, "{name} is not listed");
        let users: Vec<String> = self
            .read_lines("users")?
            .into_iter()
            .filter(|l| l.split_once(':').map(|(u, _)| u) != Some(name))
            .collect();
        write_private(&self.dir.join("users"), &(users.join("\n") + "\n"))?;
        self.write_robots(&robots)?;
        let _ = std::fs::remove_file(self.dir.join(format!("{name}.password")));
        self.write_router()?;
        Ok(format!("{name} removed; restart the router"))
    }

    fn write_robots(&self, robots: &[(String, Role)]) -> anyhow::Result<()> {
        let text: String = robots
            .iter()
            .map(|(n, r)| format!("{n} {}\n", r.name()))
            .collect();
        write_private(&self.dir.join("robots"), &text)
    }

    fn write_router(&self) -> anyhow::Result<()> {
        let listen = self.read_lines("listen")?;
        anyhow::ensure!(
            !listen.is_empty(),
            "{}: no endpoints; run `credentials init --listen tcp/HOST:7447` first",
            self.dir.join("listen").display()
        );
        let users = std::path::absolute(self.dir.join("users"))?;
        let cfg = acl::router_config(
            &listen,
            &users,
            &self.robots()?,
            nqr_node::config::NetworkConfig::default().max_message_bytes,
        )?;
        write_private(
            &self.dir.join("router.json5"),
            &(serde_json::to_string_pretty(&cfg)? + "\n"),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn robots_are_added_rotated_and_removed_with_private_files() {
        let dir = tempfile::tempdir().unwrap();
        let c = Credentials::new(dir.path());
        assert!(c.add("G001", Some(Role::Grower)).is_err(), "init first");
        c.init(&["tcp/127.0.0.1:7447".into()]).unwrap();
        c.add("G001", Some(Role::Grower)).unwrap();
        c.add("S00", Some(Role::Seeder)).unwrap();
        let pw1 = std::fs::read_to_string(dir.path().join("G001.password")).unwrap();
        c.add("G001", None).unwrap(); // rotation keeps the role
        let pw2 = std::fs::read_to_string(dir.path().join("G001.password")).unwrap();
        assert_ne!(pw1, pw2);
        assert_eq!(pw2.trim().len(), 48);
        let users = std::fs::read_to_string(dir.path().join("users")).unwrap();
        assert!(users.contains(&format!("G001:{}", pw2.trim())) && !users.contains(pw1.trim()));
        assert_eq!(
            c.robots().unwrap(),
            [
                ("S00".to_string(), Role::Seeder),
                ("G001".to_string(), Role::Grower)
            ]
        );
        for f in ["users", "G001.password", "router.json5", "robots"] {
            let mode = std::fs::metadata(dir.path().join(f))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o077, 0, "{f} is readable by others");
        }
        let router = std::fs::read_to_string(dir.path().join("router.json5")).unwrap();
        zenoh::Config::from_json5(&router).unwrap();
        assert!(router.contains("nqr/v1/announce/G001"));
        c.remove("G001").unwrap();
        assert!(!dir.path().join("G001.password").exists());
        let router = std::fs::read_to_string(dir.path().join("router.json5")).unwrap();
        assert!(!router.contains("G001"));
        assert!(c.add("**", Some(Role::Grower)).is_err());
        assert!(c.add("G002", None).is_err(), "a new robot needs a role");
    }
}
