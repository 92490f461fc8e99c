//! The `worker` binary. `worker train` runs one `(w_j, seed)` job locally
//! with a progress bar and prints its section 8 metrics.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use worker::{run_job, JobError, JobSpec, Progress};

#[global_allocator]
static GLOBAL: worker::alloc::Allocator = worker::alloc::ALLOCATOR;

#[derive(Parser)]
#[command(name = "worker", version, about = "Trains and tests DDPG merging policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train and test one (w_j, seed) job locally.
    #[command(
        after_help = "Examples:\n  worker train --wj 0.00075 --seed 1 --train-steps 200000 --test-steps 50000 --out runs/a\n  worker train --wj 0.00075 --seed 1 --train-steps 200000 --test-steps 50000 --resume runs/a\n\nEnvironment: RUST_LOG (log filter, default info)."
    )]
    Train(TrainArgs),
    /// Lease and run jobs from a coordinator until there is no more work.
    #[command(
        after_help = "Examples:\n  worker join --coordinator 10.0.0.5:50051 --jobs 4\n  worker join --coordinator https://coordinator.example:50051 --tls-ca ca.pem --token-file token --wait\n\nEnvironment: COORDINATOR_URL (as --coordinator), RUST_LOG (log filter, default info)."
    )]
    Join(JoinArgs),
}

#[derive(clap::Args)]
struct JoinArgs {
    /// Coordinator URL.
    #[arg(long, env = "COORDINATOR_URL", default_value = "http://127.0.0.1:50051")]
    coordinator: String,
    /// File holding the coordinator's bearer token.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Jobs to run at once, each on its own thread (1 to 4096).
    #[arg(long, default_value_t = 1, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=4096))]
    jobs: usize,
    /// Threads each job's matrix products use: a count (1 to 256), or
    /// `auto` for the cores shared among the jobs running, so that a
    /// sweep's last jobs use the cores the others left. The results are
    /// bit-identical whatever the count.
    #[arg(long, default_value = "1")]
    threads_per_job: worker::ThreadsPerJob,
    /// Keep waiting for work when every sweep is finished.
    #[arg(long)]
    wait: bool,
    /// Local directory for checkpoints.
    #[arg(long, default_value = "worker-data")]
    work_dir: PathBuf,
    /// Keep each job's work directory after the coordinator has
    /// acknowledged the job's end (by default it is deleted).
    #[arg(long)]
    keep_work: bool,
    /// PEM CA certificate to trust for an https:// coordinator (default:
    /// the system's roots).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Without --wait: exit with an error if the coordinator cannot be
    /// reached within this time, e.g. 2m or 90s.
    #[arg(long, default_value = "2m", value_parser = proto::cli::parse_duration)]
    register_timeout: std::time::Duration,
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
    /// The learner: ddpg (the study's) or td3, with the study's settings.
    #[arg(long, default_value = "ddpg", value_parser = algorithm)]
    algorithm: worker::Algorithm,
}

fn algorithm(s: &str) -> Result<worker::Algorithm, String> {
    serde_json::from_value(serde_json::Value::String(s.to_owned()))
        .map_err(|_| format!("`{s}` is no algorithm: ddpg or td3"))
}

fn main() -> ExitCode {
    // Both subcommands train.
    worker::alloc::keep_memory();
    proto::cli::init_logging("info");
    let cli = Cli::parse();
    match cli.command {
        Command::Join(args) => match join(args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e:#}");
                ExitCode::from(join_exit_code(&e))
            }
        },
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

/// The README's exit codes for `join`: 2 when the coordinator or this
/// machine refuses what was given (the token, the URL, the TLS settings,
/// the protocol version), 1 for anything else.
fn join_exit_code(e: &anyhow::Error) -> u8 {
    let refused = e.chain().any(|c| {
        let status = c.downcast_ref::<tonic::Status>().is_some_and(|s| {
            use tonic::Code::{FailedPrecondition, InvalidArgument, Unauthenticated};
            matches!(s.code(), Unauthenticated | InvalidArgument | FailedPrecondition)
        });
        status || c.is::<proto::auth::TokenFileError>() || c.is::<proto::endpoint::EndpointError>()
    });
    if refused {
        2
    } else {
        1
    }
}

fn join(args: JoinArgs) -> anyhow::Result<()> {
    let token = args.token_file.as_deref().map(proto::auth::read_token_file).transpose()?;
    let tls_ca = match &args.tls_ca {
        Some(p) => Some(std::fs::read(p).with_context(|| format!("reading --tls-ca {}", p.display()))?),
        None => None,
    };
    let opts = worker::join::JoinOptions {
        url: args.coordinator,
        token,
        jobs: args.jobs,
        wait: args.wait,
        work_dir: args.work_dir,
        keep_work: args.keep_work,
        tls_ca,
        register_timeout: (!args.wait).then_some(args.register_timeout),
        threads_per_job: args.threads_per_job,
    };
    let rt = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            interrupted(&mut term).await;
            tracing::info!("shutting down: checkpointing and releasing leases (again to exit now)");
            let _ = tx.send(true);
            interrupted(&mut term).await;
            tracing::warn!("second signal: exiting without waiting for running jobs");
            std::process::exit(130);
        });
        worker::join::join(opts, rx).await
    })
}

/// Waits for SIGINT or SIGTERM.
async fn interrupted(term: &mut Option<tokio::signal::unix::Signal>) {
    let sigterm = async {
        match term.as_mut() {
            Some(t) => {
                t.recv().await;
            }
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        () = sigterm => {}
    }
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    let spec = JobSpec {
        train_steps: args.train_steps,
        test_steps: args.test_steps,
        checkpoint_every: args.checkpoint_every,
        ..JobSpec::study(args.w_j, args.seed)
    };
    let spec = JobSpec { ddpg: worker::DdpgConfig { algorithm: args.algorithm, ..spec.ddpg.clone() }, ..spec };
    let out = args.resume.clone().or(args.out.clone());
    let checkpoints = out.as_ref().map(|d| d.join("checkpoints"));
    let bar = ProgressBar::new(spec.train_steps + spec.test_steps);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>5} [{bar:40}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .context("progress template")?
            .progress_chars("=> "),
    );
    let mut on_progress = |p: Progress| match p {
        Progress::Train { step, records, recent_return, .. } => {
            bar.set_prefix("train");
            bar.set_position(step);
            bar.set_message(format!(
                "{} episodes, recent return {}",
                records.len(),
                recent_return.map_or("-".into(), |r| format!("{r:.3}"))
            ));
        }
        Progress::Checkpointed { step, .. } => tracing::debug!(step, "checkpoint written"),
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
        // The return is the training signal, not a test metric: it is in
        // the JSON, not in this table.
        for metric in sim_core::METRICS.iter().filter(|m| m.name != "avg_return") {
            println!("  {:<24} {:.4}", metric.name, (metric.read)(m));
        }
    }
    Ok(())
}
