//! nqr-seeder command line: wiring only (see the library).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use nqr_seeder::SeederConfig;

#[derive(Parser)]
#[command(version, about = "N-QR seeder: matches seeding rafts to grow rafts")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Load and check the configuration, then print it as JSON.
    CheckConfig {
        #[arg(
            long,
            env = "NQR_SEEDER_CONFIG",
            default_value = "/etc/nqr/seeder.toml"
        )]
        config: PathBuf,
    },
    /// Run the matcher daemon until SIGTERM or Ctrl-C.
    Run {
        #[arg(
            long,
            env = "NQR_SEEDER_CONFIG",
            default_value = "/etc/nqr/seeder.toml"
        )]
        config: PathBuf,
    },
    /// The farm at a glance, from the seeder's database and status (safe beside the
    /// running daemon): which grow raft each seeding raft became or is best guessed
    /// to be, how sure, and what is wrong.
    Rafts {
        #[arg(
            long,
            env = "NQR_SEEDER_CONFIG",
            default_value = "/etc/nqr/seeder.toml"
        )]
        config: PathBuf,
        /// JSON instead of the table.
        #[arg(long)]
        json: bool,
        /// Only the seeding rafts without a decision.
        #[arg(long)]
        undecided: bool,
        /// One grower's bench instead: which seeding raft each of its grow rafts came from.
        #[arg(long)]
        grower: Option<String>,
        /// Exit 1 when a problem is listed (for a monitoring check).
        #[arg(long)]
        check: bool,
        /// Write the view as a web page to this file instead (replaced whole, so a
        /// browser or web server never reads half of it).
        #[arg(long, value_name = "FILE")]
        html: Option<PathBuf>,
    },
    /// A Zenoh router: open on the given endpoints (tests and the demo), or as a
    /// configuration says (`credentials`' router.json5: authenticated, access-controlled).
    Router {
        #[arg(
            long,
            value_delimiter = ',',
            required_unless_present = "config",
            conflicts_with = "config"
        )]
        listen: Vec<String>,
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// The farm's robot credentials and the router configuration that enforces them.
    Credentials {
        /// Where they are kept (readable by its owner only).
        #[arg(long, default_value = "/etc/nqr/zenoh")]
        dir: PathBuf,
        #[command(subcommand)]
        action: CredentialsAction,
    },
    /// Seed position against growth (paper §IV-C) on a farm directory: JSON, CSV,
    /// markdown and a histogram plot in OUT; prints the markdown.
    Growth {
        /// A farm directory (links: the simulator's truth)...
        #[arg(
            long,
            conflicts_with = "seeder_config",
            required_unless_present = "seeder_config"
        )]
        data: Option<PathBuf>,
        /// ...or a seeder's configuration (links: its decisions, growth: its database).
        #[arg(long)]
        seeder_config: Option<PathBuf>,
        /// With --seeder-config: leave out decisions with a smaller margin.
        #[arg(long, default_value_t = 0.1)]
        min_margin: f32,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Only the first N seeding rafts (and the benches their grow rafts are on).
        #[arg(long)]
        limit: Option<usize>,
        /// Images analysed at once (default: one per core), each worker with its own models.
        #[arg(long)]
        workers: Option<usize>,
        /// With --data: fail (exit 1, after writing the report) when a smaller share of
        /// either side's rafts is aligned; 0 turns the check off.
        #[arg(long, default_value_t = nqr_core::health::MIN_ALIGNED_SHARE)]
        min_aligned: f64,
    },
}

#[derive(Subcommand)]
enum CredentialsAction {
    /// Start: the router's endpoints.
    Init {
        #[arg(long, required = true, value_delimiter = ',')]
        listen: Vec<String>,
    },
    /// Add a robot, or give a listed one a new password (rotation).
    Add {
        name: String,
        /// grower, seeder or observer (read-only decisions); kept when rotating.
        #[arg(long)]
        role: Option<String>,
    },
    /// Take a robot off the network.
    Remove { name: String },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("nqr-seeder: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let json = match cli.command {
        Command::CheckConfig { config } => {
            serde_json::to_string_pretty(&SeederConfig::load(&config)?)?
        }
        Command::Run { config } => {
            nqr_node::logging::init();
            let cfg = SeederConfig::load(&config)?;
            let rt = tokio::runtime::Runtime::new()?;
            let stats = rt.block_on(async {
                // Signal handlers first: a stop during start-up is honoured, not fatal.
                let stop = nqr_node::logging::terminated();
                nqr_seeder::daemon::run(cfg, stop).await
            })?;
            serde_json::to_string_pretty(&stats)?
        }
        Command::Rafts {
            config,
            json,
            undecided,
            grower,
            check,
            html,
        } => {
            let mut report = nqr_seeder::rafts::read(&SeederConfig::load(&config)?)?;
            if undecided {
                report = report.undecided();
            }
            if let Some(path) = &html {
                if let Some(g) = &grower {
                    report = report.only_grower(g);
                }
                let now = jiff::Timestamp::now().strftime("%Y-%m-%d %H:%M:%S");
                let page = nqr_seeder::page::html(&report, &now.to_string());
                nqr_node::logging::replace_file(path, &page)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                nqr_node::logging::print(&format!(
                    "wrote {}: {} seeding rafts, {} problem(s)",
                    path.display(),
                    report.rafts.len(),
                    report.problems.len()
                ))?;
                if check && !report.problems.is_empty() {
                    anyhow::bail!("{} problem(s), listed on the page", report.problems.len());
                }
                return Ok(());
            }
            let text = match (json, &grower) {
                (true, Some(g)) => serde_json::to_string_pretty(&report.clone().only_grower(g))?,
                (true, None) => serde_json::to_string_pretty(&report)?,
                (false, Some(g)) => report.bench_text(g),
                (false, None) => report.text(),
            };
            nqr_node::logging::print(text.trim_end())?;
            if check && !report.problems.is_empty() {
                anyhow::bail!("{} problem(s), listed above", report.problems.len());
            }
            return Ok(());
        }
        Command::Router { listen, config } => {
            nqr_node::logging::init();
            let zc = match &config {
                Some(p) => zenoh::Config::from_file(p)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
                None => {
                    let net = nqr_node::config::NetworkConfig {
                        mode: "router".into(),
                        listen: listen.clone(),
                        ..Default::default()
                    };
                    net.validate("router")?;
                    nqr_node::link::zenoh_config(&net)?
                }
            };
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                let session = zenoh::open(zc)
                    .await
                    .map_err(|e| anyhow::anyhow!("cannot start the router: {e}"))?;
                tracing::info!(endpoints = ?listen, config = ?config, "router up");
                nqr_node::logging::terminated().await;
                session.close().await.map_err(|e| anyhow::anyhow!("{e}"))
            })?;
            String::new()
        }
        Command::Credentials { dir, action } => {
            let c = nqr_seeder::credentials::Credentials::new(&dir);
            match action {
                CredentialsAction::Init { listen } => c.init(&listen)?,
                CredentialsAction::Add { name, role } => {
                    let role = role
                        .as_deref()
                        .map(nqr_node::acl::Role::parse)
                        .transpose()?;
                    c.add(&name, role)?
                }
                CredentialsAction::Remove { name } => c.remove(&name)?,
            }
        }
        Command::Growth {
            data,
            seeder_config,
            min_margin,
            models,
            out,
            limit,
            workers,
            min_aligned,
        } => {
            match (data, seeder_config) {
                (Some(data), _) => {
                    let workers = workers.unwrap_or_else(|| {
                        std::thread::available_parallelism().map_or(1, |n| n.get())
                    });
                    let res = nqr_seeder::growth::analyse(&data, &models, &out, limit, workers)?;
                    nqr_node::logging::print(&std::fs::read_to_string(out.join("growth.md"))?)?;
                    return res
                        .check_aligned(&data, min_aligned)
                        .map_err(anyhow::Error::msg);
                }
                (None, Some(cfg)) => {
                    nqr_seeder::growth::analyse_seeder(
                        &SeederConfig::load(&cfg)?,
                        &out,
                        min_margin,
                    )?;
                }
                (None, None) => anyhow::bail!("give --data or --seeder-config"),
            }
            std::fs::read_to_string(out.join("growth.md"))?
        }
    };
    nqr_node::logging::print(&json)?;
    Ok(())
}
