//! The `coordinator` binary: `serve`; `sweep`, the whole product on one
//! machine; and the client subcommands (`submit`, `status`, `jobs`,
//! `cancel`, `delete`, `health`, and the result queries `pareto`, `export`, `compare`
//! and `plot`), which talk to a running coordinator (`--coordinator URL`, or
//! `COORDINATOR_URL`) or read a stopped one's store (`--data DIR`). Flags
//! are in [`args`]; everything else is the library's.

mod args;

use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use args::{BootArgs, Cli, Command, Conn, ServeArgs};
use clap::Parser;
use coordinator::analysis::adaptive::Targets;
use coordinator::analysis::aggregate::Report;
use coordinator::analysis::stats;
use coordinator::error::CoordError;
use coordinator::local_sweep::{self, LocalOptions};
use coordinator::model::ids::{JobId, SweepId};
use coordinator::model::jobs::now_ms;
use coordinator::model::sweep_file::SweepError;
use coordinator::output::report::{TableView, UnknownMetric};
use coordinator::output::{explain, plot, report, status as view, terminal, usage};
use coordinator::query::runs::{self, Detail, SweepData};
use coordinator::query::snapshot::{self, Snapshot};
use coordinator::rpc::client::{self, ClientError};
use coordinator::rpc::incoming::Limits;
use coordinator::rpc::server::{self, Options};
use coordinator::runtime::priority::Demotion;
use coordinator::store::{Store, StoreError};
use coordinator::Scheduler;

// `coordinator sweep` trains its workers in this process.
#[global_allocator]
static GLOBAL: worker::alloc::Allocator = worker::alloc::ALLOCATOR;

#[tokio::main]
async fn main() -> ExitCode {
    let cli = Cli::parse();
    // The local sweep draws progress bars: log only warnings unless asked.
    let local = matches!(cli.command, Command::Sweep { .. });
    let default = if local { "warn" } else { "info" };
    if local {
        // Its workers train in this process.
        worker::alloc::keep_memory();
    } else if matches!(cli.command, Command::Serve(_)) {
        worker::alloc::keep_memory_while_serving();
    }
    proto::cli::init_logging(default);
    match run(cli).await {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", explain::describe(e.as_ref(), client::fault(e.as_ref())));
            ExitCode::from(exit_code(&e))
        }
    }
}

/// The exit code of a failure (README, "Exit codes"): 2 when what was
/// asked is refused as given (a sweep file, an unknown sweep or job, no or
/// wrong credentials, a `--data` path that holds no store; clap exits 2 for
/// bad flags too), 1 when it could not be carried out (unreachable,
/// damaged, I/O, anything else). 0 and 130 (interrupted) are not failures.
fn exit_code(e: &anyhow::Error) -> u8 {
    let refused = e.chain().any(|c| {
        let status = c.downcast_ref::<tonic::Status>().or_else(|| match c.downcast_ref::<ClientError>() {
            Some(ClientError::Rpc(s)) => Some(s),
            _ => None,
        });
        let status_refused = status.is_some_and(|s| {
            matches!(s.code(), tonic::Code::InvalidArgument | tonic::Code::NotFound | tonic::Code::Unauthenticated)
        });
        let coord_refused = c.downcast_ref::<CoordError>().is_some_and(|e| {
            matches!(
                e,
                CoordError::Invalid { .. } | CoordError::Id(_) | CoordError::Sweep(_) | CoordError::NotFound { .. }
            )
        });
        let file_refused = c.downcast_ref::<SweepError>().is_some();
        let store_refused = c.downcast_ref::<StoreError>().is_some_and(|e| {
            matches!(e, StoreError::Missing { .. } | StoreError::NotOurs { .. } | StoreError::Outdated { .. })
        });
        status_refused || coord_refused || file_refused || store_refused
    });
    if refused {
        2
    } else {
        1
    }
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Serve(a) => serve(a).await.map(|()| ExitCode::SUCCESS),
        Command::Submit { file, new_revision, conn } => {
            let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
            let r = client::submit(&mut connect(&conn).await?, text, new_revision).await?;
            let shared = match r.shared {
                0 => String::new(),
                n => format!(" ({n} of them shared with other sweeps, trained once)"),
            };
            match (&r.revised, r.created) {
                (Some(v), _) => println!(
                    "sweep {} revised (revision {}): {} added{shared}, {} kept, {} dropped: {} jobs",
                    r.sweep, v.number, v.added, v.kept, v.dropped, r.jobs
                ),
                (None, true) => println!("sweep {} submitted: {} jobs{shared}", r.sweep, r.jobs),
                (None, false) => {
                    println!("sweep {} already stored (resubmission is idempotent): {} jobs", r.sweep, r.jobs)
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Retry { sweep, diverged, conn } => {
            let (id, r) = client::retry(&mut connect(&conn).await?, &sweep, diverged).await?;
            println!(
                "sweep {id}: {} runs queued again ({} failed, {} cancelled, {} diverged)",
                r.total(),
                r.failed,
                r.cancelled,
                r.diverged
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Status { sweep, json, watch, conn } => loop {
            let s = status(&conn, sweep.as_deref()).await?;
            if json {
                println!("{}", view::to_json(&s));
            } else {
                // Watching in a terminal redraws in place: home, then clear.
                if watch && std::io::IsTerminal::is_terminal(&std::io::stdout()) {
                    print!("\x1b[H\x1b[2J");
                }
                print!("{}", view::status_text(&s));
            }
            if !watch || !s.any_open() {
                return Ok(ExitCode::SUCCESS);
            }
            tokio::time::sleep(Duration::from_secs(2)).await;
        },
        Command::Jobs { sweep, json, conn } => {
            let s = status(&conn, sweep.as_deref()).await?;
            if json {
                println!("{}", view::jobs_json(&s));
            } else {
                print!("{}", view::jobs_text(&s));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Export { sweep, format, conn } => {
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            print!("{}", report::export(&data, format.into())?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Download { run, out, conn } => {
            // Over gRPC only: the nets live in the checkpoint database,
            // which a stopped store's read-only open leaves unopened.
            let files = client::run_files(&mut connect(&conn).await?, &JobId(run)).await?;
            write_files(&out, &files)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Pareto { sweep, format, metrics, width, boot, conn } => {
            let width = width.map(usize::from).or_else(terminal::stdout_columns);
            let table = TableView::new(&metrics, width)?;
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            let (report, targets) = aggregate(&data, &boot);
            print!("{}", report::pareto(&report, targets.as_ref(), format.into(), &table)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { sweep, metric, a, b, conn } => {
            let read = sim_core::metric(metric).map(|m| m.read).ok_or_else(|| UnknownMetric(metric.into()))?;
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            let sample = |w: f64| -> anyhow::Result<Vec<f64>> {
                if !data.grid.contains(&w) {
                    bail!("w_j {w} is not in sweep {} (grid: {:?})", data.id, data.grid);
                }
                Ok(data
                    .runs
                    .iter()
                    .filter(|r| r.run.w_j == w)
                    .filter_map(|r| r.run.metrics.as_ref().map(read))
                    .collect())
            };
            let (x, y) = (sample(a)?, sample(b)?);
            let p = stats::prob_less(&x, &y).context("both weights need at least one finished run")?;
            println!("P({metric} at w_j {a} < at w_j {b}) = {p:.3} over {} x {} seeds", x.len(), y.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Plot { sweep, out, boot, conn } => {
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Full).await?;
            for f in plot::plot_all(&data, &aggregate(&data, &boot).0, &out)? {
                println!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep { file, local_workers, data, lease_ttl, boot } => {
            local_sweep(&file, local_workers, &data, lease_ttl, &boot).await
        }
        Command::Du { data } => {
            let dir = Store::locate(&data).with_context(|| format!("opening data directory {}", data.display()))?;
            // The checkpoint database is counted too: a writable open.
            let usage = open_store(&dir)?.usage(&dir).context("reading the store")?;
            print!("{}", usage::du(&usage));
            Ok(ExitCode::SUCCESS)
        }
        Command::Gc { data } => {
            let dir = Store::locate(&data).with_context(|| format!("opening data directory {}", data.display()))?;
            let done = open_store(&dir)?.collect_garbage().context("collecting")?;
            println!("{}", usage::collected(&done));
            Ok(ExitCode::SUCCESS)
        }
        Command::Migrate { data } => {
            let dir = Store::locate(&data).with_context(|| format!("opening data directory {}", data.display()))?;
            let store = open_store(&dir)?;
            println!("{}", usage::upgraded(&dir, store.upgraded()));
            Ok(ExitCode::SUCCESS)
        }
        Command::Events { data } => {
            for e in read_store(&data)?.events()? {
                println!("{e}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Health { conn } => {
            no_data(&conn)?;
            println!("{}", client::health(&conn.endpoint()).await?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Delete { sweep, force, conn } => {
            let n = client::delete(&mut connect(&conn).await?, &SweepId(sweep.clone()), force).await?;
            println!("sweep {sweep} deleted: {n} jobs");
            Ok(ExitCode::SUCCESS)
        }
        Command::Cancel { sweep, conn } => {
            client::cancel(&mut connect(&conn).await?, &SweepId(sweep.clone())).await?;
            println!("sweep {sweep} cancelled");
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn aggregate(data: &SweepData, boot: &BootArgs) -> (Report, Option<Targets>) {
    data.report(boot.bootstrap())
}

async fn local_sweep(
    file: &Path,
    workers: Option<usize>,
    data: &Path,
    lease_ttl: Duration,
    boot: &BootArgs,
) -> anyhow::Result<ExitCode> {
    let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let workers = match workers {
        Some(0) => bail!("--local-workers must be at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let opts = LocalOptions {
        data: data.to_owned(),
        workers,
        lease_ttl_ms: (lease_ttl.as_millis() as u64).max(100),
        progress: true,
    };
    let stop = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let outcome = local_sweep::run_local(&text, &opts, stop).await?;
    let runs = outcome.results;
    let (report, targets) = aggregate(&runs, boot);
    print!(
        "{}{}",
        report::pareto_table(&report, &TableView { width: terminal::stdout_columns(), ..TableView::default() }),
        targets.as_ref().map(report::targets_text).unwrap_or_default()
    );
    let out = data.join("plots");
    let files = plot::plot_all(&runs, &report, &out)?;
    eprintln!("{} figures in {}", files.len() / 2, out.display());
    if outcome.complete {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("interrupted: run the same command again to resume");
        Ok(ExitCode::from(130))
    }
}

async fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let token = a.token_file.as_deref().map(proto::auth::read_token_file).transpose()?;
    if !a.listen.ip().is_loopback() && token.is_none() && !a.insecure {
        bail!("refusing to serve on non-loopback {} without --token-file (pass --insecure to override)", a.listen);
    }
    let ttl = a.lease_ttl.as_millis() as u64;
    if ttl < 100 {
        bail!("--lease-ttl must be at least 100ms");
    }
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some((
            std::fs::read(c).with_context(|| format!("reading --tls-cert {}", c.display()))?,
            std::fs::read(k).with_context(|| format!("reading --tls-key {}", k.display()))?,
        )),
        _ => None,
    };
    let opts = Options {
        token,
        heartbeat_ms: (ttl / 3).max(50),
        tls,
        limits: Limits::for_this_process(),
        checkpoint_mb_per_s: a.checkpoint_mb_per_s,
        background: if a.shares_machine { Demotion::SHARED } else { Demotion::DEDICATED },
    };
    // Everything that can be refused is refused before the store is
    // touched or "listening" is printed.
    server::check(&opts).context("--tls-cert and --tls-key do not make a TLS identity")?;
    let listener = tokio::net::TcpListener::bind(a.listen).await.with_context(|| format!("binding {}", a.listen))?;
    let state = Arc::new(Scheduler::open(open_store(&a.data)?, ttl, now_ms())?);
    // Tests and scripts read the bound address (useful with port 0).
    tracing::info!(addr = %listener.local_addr()?, data = %a.data.display(), "coordinator listening");
    let scheme = if opts.tls.is_some() { "https" } else { "http" };
    // One write, whose failure is ignored: a server whose stderr reader
    // went away (a script that read the address and closed its pipe) must
    // keep serving, where `eprintln!` would panic.
    let addr = listener.local_addr()?;
    let _ = write!(
        std::io::stderr().lock(),
        "listening on {addr}\ndashboard on {scheme}://{addr}/ (HTTP API: /api/v1/sweeps, health: /healthz)\n"
    );
    // SIGINT or SIGTERM: stop accepting, finish the RPCs in flight, flush.
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("installing the SIGTERM handler")?;
    let shutdown = async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        tracing::info!("shutting down");
    };
    server::run(listener, state, opts, shutdown).await
}

fn open_store(dir: &Path) -> anyhow::Result<Store> {
    Store::open(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// The store of a stopped coordinator, for the commands that only read it.
fn read_store(dir: &Path) -> anyhow::Result<Store> {
    Store::open_existing(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// Refuses `--data` for the subcommands that need a running coordinator.
fn no_data(conn: &Conn) -> anyhow::Result<()> {
    if conn.data.is_some() {
        bail!("this command needs a running coordinator; --data serves status, jobs, pareto, export, compare and plot");
    }
    Ok(())
}

async fn connect(conn: &Conn) -> anyhow::Result<client::Client> {
    no_data(conn)?;
    Ok(client::connect(&conn.endpoint()).await?)
}

/// A status snapshot, from `--data` or over gRPC.
async fn status(conn: &Conn, sweep: Option<&str>) -> anyhow::Result<Snapshot> {
    let sweep = sweep.map(SweepId::from);
    if let Some(dir) = &conn.data {
        return Ok(snapshot::from_store(&read_store(dir)?, sweep.as_ref())?);
    }
    Ok(client::status(&mut connect(conn).await?, sweep.as_ref()).await?)
}

/// Writes `files` into `out`; a name that is not a plain file name is
/// refused before anything is written.
fn write_files(out: &Path, files: &[(String, Vec<u8>)]) -> anyhow::Result<()> {
    if let Some((bad, _)) = files.iter().find(|(n, _)| Path::new(n).file_name() != Some(std::ffi::OsStr::new(n))) {
        bail!("the coordinator sent a file named {bad:?}, which is no plain file name");
    }
    std::fs::create_dir_all(out).with_context(|| format!("making {}", out.display()))?;
    for (name, bytes) in files {
        let path = out.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}

/// A sweep's runs, from `--data` or over gRPC.
async fn sweep_data(conn: &Conn, sweep: Option<&SweepId>, detail: Detail) -> anyhow::Result<SweepData> {
    if let Some(dir) = &conn.data {
        return Ok(runs::from_store(&read_store(dir)?, sweep, detail)?);
    }
    Ok(client::sweep_data(&mut connect(conn).await?, sweep, detail).await?)
}
