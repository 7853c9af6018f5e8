//! nqr-tools command line: wiring only (see the library).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use nqr_vision::growth::PlantCover;
use serde::Deserialize;

#[derive(Parser)]
#[command(
    version,
    about = "N-QR offline tools for farm datasets: check, cut, align and score"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Open a farm dataset directory, check its labels and print what it holds as JSON.
    DatasetInfo {
        #[arg(long)]
        data: PathBuf,
    },
    /// Cut every labelled raft into a normalized raft image (PNG), as training does.
    Normalize {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Pixels per cell of the normalized raft.
        #[arg(long, default_value_t = 32)]
        cell_px: u32,
        /// Bench captures per grower to cut (from the first).
        #[arg(long, default_value_t = 1)]
        captures: u32,
    },
    /// Run the whole Rust pipeline on a farm and score it like `nqr-train eval`: prints
    /// the tables (markdown), writes every figure as JSON.
    Eval {
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Write the JSON here (`-`: to standard output, instead of the tables).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Fail (exit 1, after writing the figures) when a smaller share of either
        /// side's rafts is aligned; 0 turns the check off.
        #[arg(long, default_value_t = nqr_core::health::MIN_ALIGNED_SHARE)]
        min_aligned: f64,
        /// The grow side of seed-plant matching: plant pixels as growers with this
        /// `plant_cover` take them (`network` or `soil-contrast`).
        #[arg(long, default_value = "network", value_parser = plant_cover)]
        plant_cover: PlantCover,
    },
    /// Align a farm's images with the exported networks and print every raft found as JSON.
    Align {
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "models")]
        models: PathBuf,
        /// Only the first N images (seeding images first).
        #[arg(long)]
        limit: Option<usize>,
        /// Bench captures per grower, from its first (farm.json order).
        #[arg(long, default_value_t = 1)]
        bench_captures: usize,
    },
}

/// `network` or `soil-contrast`, as the growers' `plant_cover` spells it.
fn plant_cover(s: &str) -> Result<PlantCover, String> {
    PlantCover::deserialize(serde::de::value::StrDeserializer::<serde::de::value::Error>::new(s))
        .map_err(|_| format!("{s:?}: not a plant cover (network, soil-contrast)"))
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("nqr-tools: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let json = match cli.command {
        Command::DatasetInfo { data } => {
            serde_json::to_string_pretty(&nqr_tools::dataset_info(&data)?)?
        }
        Command::Normalize {
            data,
            out,
            cell_px,
            captures,
        } => {
            let n = nqr_tools::normalize_labelled(&data, &out, cell_px, captures)?;
            serde_json::to_string_pretty(&serde_json::json!({ "rafts": n, "out": out }))?
        }
        Command::Eval {
            data,
            models,
            json,
            min_aligned,
            plant_cover,
        } => {
            let res = nqr_tools::eval::eval(&data, &models, plant_cover)?;
            let text = serde_json::to_string_pretty(&res)?;
            let shown = match json {
                Some(p) if p.as_os_str() == "-" => text,
                Some(p) => {
                    std::fs::write(&p, format!("{text}\n"))
                        .with_context(|| format!("{}", p.display()))?;
                    nqr_tools::eval::markdown(&res)
                }
                None => nqr_tools::eval::markdown(&res),
            };
            nqr_node::logging::print(&shown)?;
            // The figures are out first: a failing farm is still looked at.
            return res
                .check_aligned(&data, min_aligned)
                .map_err(anyhow::Error::msg);
        }
        Command::Align {
            data,
            models,
            limit,
            bench_captures,
        } => serde_json::to_string(&nqr_tools::align_farm(
            &data,
            &models,
            limit,
            bench_captures,
        )?)?,
    };
    nqr_node::logging::print(&json)?;
    Ok(())
}
