//! nqr-grower command line: wiring only (see the library).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use nqr_grower::{GrowerConfig, Overrides};

#[derive(Parser)]
#[command(version, about = "N-QR grower daemon (one per bench robot)")]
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
        /// Also check that the camera directory, models and calibration exist.
        #[arg(long)]
        files: bool,
    },
    /// Run the daemon until SIGTERM or Ctrl-C.
    Run {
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
        #[arg(long, env = "NQR_CONNECT", value_delimiter = ',')]
        connect: Option<Vec<String>>,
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
        Command::CheckConfig {
            config,
            bench,
            camera_dir,
            connect,
            files,
        } => {
            let overrides = Overrides {
                bench,
                camera_dir,
                connect,
            };
            let cfg = GrowerConfig::load(&config, &overrides)?;
            if files {
                cfg.check_files()?;
            }
            println!("{}", serde_json::to_string_pretty(&cfg)?);
            Ok(())
        }
        Command::Run {
            config,
            bench,
            camera_dir,
            connect,
        } => {
            nqr_core::logging::init();
            let overrides = Overrides {
                bench,
                camera_dir,
                connect,
            };
            let cfg = GrowerConfig::load(&config, &overrides)?;
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(async {
                // Signal handlers first: a stop during start-up is honoured, not fatal.
                let stop = nqr_core::logging::terminated();
                nqr_grower::daemon::run(cfg, stop).await
            })?;
            Ok(())
        }
    }
}
