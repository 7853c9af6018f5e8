//! nqr-grower command line: wiring only (see the library).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use nqr_grower::{GrowerConfig, Overrides};

#[derive(Parser)]
#[command(version, about = "N-QR grower daemon (one per bench robot)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Where the configuration is, and what the environment or flags replace in it.
#[derive(Args)]
struct ConfigArgs {
    #[arg(
        long,
        env = "NQR_GROWER_CONFIG",
        default_value = "/etc/nqr/grower.toml"
    )]
    config: PathBuf,
    #[arg(long, env = "NQR_BENCH")]
    bench: Option<String>,
    #[arg(long, env = "NQR_CAMERA_DIR")]
    camera_dir: Option<PathBuf>,
    /// Router endpoints (comma-separated), replacing network.connect.
    #[arg(long, env = "NQR_CONNECT", value_delimiter = ',')]
    connect: Option<Vec<String>>,
}

impl ConfigArgs {
    fn load(self) -> nqr_core::Result<GrowerConfig> {
        let overrides = Overrides {
            bench: self.bench,
            camera_dir: self.camera_dir,
            connect: self.connect,
        };
        GrowerConfig::load(&self.config, &overrides)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Load and check the configuration, then print it as JSON.
    CheckConfig {
        #[command(flatten)]
        config: ConfigArgs,
        /// Also check that the camera directory, models and calibration exist.
        #[arg(long)]
        files: bool,
    },
    /// Align and encode capture images once, without the network, and print what the
    /// daemon would send (JSON): rafts, slots, codes, and time per stage.
    Encode {
        #[command(flatten)]
        config: ConfigArgs,
        /// Bench images (JPEG or PNG) taken by this robot's camera.
        #[arg(required = true)]
        images: Vec<PathBuf>,
        /// Passes of codes per raft.
        #[arg(long, default_value_t = 2)]
        passes: u32,
        /// Timed runs per image after a warm-up; the median per stage is reported.
        #[arg(long, default_value_t = 0)]
        repeat: usize,
        /// ONNX Runtime threads per model, replacing the configuration's `threads`.
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Measure the bench's slot centres from captures of a full bench by this robot's
    /// camera, and print them as a `[bench_layout]` table for the configuration (rows
    /// and cols from the configuration's). For lenses and mounts that do not see the
    /// bench as a regular grid: a fisheye, a tilted camera.
    Layout {
        #[command(flatten)]
        config: ConfigArgs,
        /// Captures of the bench with every slot holding a raft (several are averaged).
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Run the daemon until SIGTERM or Ctrl-C.
    Run {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// The grower's health at a glance, from its status file: what it did, and the
    /// problems to look at.
    Status {
        #[command(flatten)]
        config: ConfigArgs,
        /// Exit 1 when a problem is listed (for a monitoring check).
        #[arg(long)]
        check: bool,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("nqr-grower: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::CheckConfig { config, files } => {
            let cfg = config.load()?;
            if files {
                cfg.check_files()?;
            }
            nqr_node::logging::print(&serde_json::to_string_pretty(&cfg)?)?;
            Ok(())
        }
        Command::Encode {
            config,
            images,
            passes,
            repeat,
            threads,
        } => {
            let mut cfg = config.load()?;
            if let Some(t) = threads {
                cfg.threads = t;
            }
            let report = nqr_grower::encode::encode(&cfg, &images, passes, repeat)?;
            nqr_node::logging::print(&serde_json::to_string_pretty(&report)?)?;
            Ok(())
        }
        Command::Layout { config, images } => {
            let measured = nqr_grower::layout::measure(&config.load()?, &images)?;
            nqr_node::logging::print(&measured.toml())?;
            Ok(())
        }
        Command::Status { config, check } => {
            let health = nqr_grower::status::read(&config.load()?)?;
            nqr_node::logging::print(&health.text())?;
            if check && !health.problems.is_empty() {
                anyhow::bail!("{} problem(s), listed above", health.problems.len());
            }
            Ok(())
        }
        Command::Run { config } => {
            nqr_node::logging::init();
            let cfg = config.load()?;
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                // Signal handlers first: a stop during start-up is honoured, not fatal.
                let stop = nqr_node::logging::terminated();
                nqr_grower::daemon::run(cfg, stop).await
            })?;
            Ok(())
        }
    }
}
