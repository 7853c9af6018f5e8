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
    /// Open a farm dataset directory, check its labels and print what it holds as JSON.
    DatasetInfo {
        #[arg(long)]
        data: PathBuf,
    },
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
        Command::DatasetInfo { data } => {
            serde_json::to_string_pretty(&nqr_seeder::dataset_info(&data)?)?
        }
    };
    println!("{json}");
    Ok(())
}
