//! The `worker` binary. `worker train` runs one `(w_j, seed)` job locally
//! with a progress bar and prints its section 8 metrics.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use worker::{run_job, JobError, JobSpec, Progress};

#[derive(Parser)]
#[command(name = "worker", version, about = "Trains and tests DDPG merging policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train and test one (w_j, seed) job locally.
    Train(TrainArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Jerk weight of the reward (>= 0).
    #[arg(long = "wj", allow_negative_numbers = true)]
    w_j: f64,
    /// Job seed.
    #[arg(long)]
    seed: u64,
    /// Training budget in control steps.
    #[arg(long, default_value_t = 1_500_000)]
    train_steps: u64,
    /// Test budget in control steps.
    #[arg(long, default_value_t = 1_500_000)]
    test_steps: u64,
    /// Training steps between checkpoints (with --out or --resume).
    #[arg(long, default_value_t = 100_000)]
    checkpoint_every: u64,
    /// Directory for metrics.json, training.csv, traces/ and checkpoints/.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the newest checkpoint in DIR (the --out of an earlier run).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Print the metrics as one JSON object.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Train(args) => match train(args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e:#}");
                let usage = e.downcast_ref::<JobError>().is_some_and(|j| {
                    matches!(
                        j,
                        JobError::Spec(_)
                            | JobError::Mismatch { .. }
                            | JobError::Checkpoint(worker::checkpoint::CheckpointError::Missing(_))
                    )
                });
                ExitCode::from(if usage { 2 } else { 1 })
            }
        },
    }
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    let spec = JobSpec {
        train_steps: args.train_steps,
        test_steps: args.test_steps,
        checkpoint_every: args.checkpoint_every,
        ..JobSpec::study(args.w_j, args.seed)
    };
    let out = args.resume.clone().or(args.out.clone());
    let checkpoints = out.as_ref().map(|d| d.join("checkpoints"));
    let bar = ProgressBar::new(spec.train_steps + spec.test_steps);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>5} [{bar:40}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .context("progress template")?
            .progress_chars("=> "),
    );
    let mut on_progress = |p: Progress| match p {
        Progress::Train { step, episodes, recent_return, .. } => {
            bar.set_prefix("train");
            bar.set_position(step);
            bar.set_message(format!(
                "{episodes} episodes, recent return {}",
                recent_return.map_or("-".into(), |r| format!("{r:.3}"))
            ));
        }
        Progress::Test { step, episodes, .. } => {
            bar.set_prefix("test");
            bar.set_position(spec.train_steps + step);
            bar.set_message(format!("{episodes} episodes"));
        }
    };
    let result = run_job(&spec, checkpoints.as_deref(), args.resume.is_some(), &mut on_progress)?;
    bar.finish_and_clear();
    if let Some(dir) = &out {
        worker::output::write(dir, &result)?;
    }
    let m = &result.metrics;
    if args.json {
        println!("{}", serde_json::to_string(m)?);
    } else {
        println!("w_j {} seed {}: {} test episodes", spec.w_j, spec.seed, m.episodes);
        for (name, v) in [
            ("collision_rate", m.collision_rate),
            ("success_rate", m.success_rate),
            ("stop_rate", m.stop_rate),
            ("timeout_rate", m.timeout_rate),
            ("avg_jerk", m.avg_jerk),
            ("avg_accel", m.avg_accel),
            ("avg_velocity", m.avg_velocity),
            ("merge_ahead_rate", m.merge_ahead_rate),
            ("merge_behind_rate", m.merge_behind_rate),
            ("multi_order_change_rate", m.multi_order_change_rate),
        ] {
            println!("  {name:<24} {v:.4}");
        }
    }
    Ok(())
}
