//! The `coordinator` binary: `serve`; `sweep`, the whole product on one
//! machine; and the client subcommands (`submit`, `status`, `jobs`,
//! `cancel`, `delete`, `health`, and the result queries `pareto`, `export`, `compare`
//! and `plot`), which talk to a running coordinator (`--coordinator URL`, or
//! `COORDINATOR_URL`) or read a stopped one's store (`--data DIR`). Flags
//! are in [`args`]; everything else is the library's.

#[macro_use]
mod out;
mod args;
mod commands;

use commands::*;

use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use args::{BootArgs, Cli, Command, ServeArgs};
use clap::Parser;
use coordinator::error::CoordError;
use coordinator::local_sweep::{self, LocalOptions};
use coordinator::model::ids::{JobId, SweepId};
use coordinator::model::jobs::now_ms;
use coordinator::model::sweep_file::SweepError;
use coordinator::output::report::TableView;
use coordinator::output::{explain, report, terminal};
use coordinator::query::run_files;
use coordinator::query::runs::Detail;
use coordinator::rpc::client::{self, ClientError};
use coordinator::rpc::incoming::Limits;
use coordinator::rpc::server::{self, Options};
use coordinator::runtime::priority::Demotion;
use coordinator::store::StoreError;
use coordinator::web::AllowedHosts;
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
            let code = exit_code(&e);
            if code == server::STORE_FAILED_EXIT {
                // Now, not through the runtime's drop, which would wait for
                // threads stuck in the failed store for ever.
                std::process::exit(code.into());
            }
            ExitCode::from(code)
        }
    }
}

/// The exit code of a failure (README, "Exit codes"): 2 when what was
/// asked is refused as given (a sweep file, an unknown sweep or job, no or
/// wrong credentials, a `--data` path that holds no store; clap exits 2 for
/// bad flags too), 1 when it could not be carried out (unreachable,
/// damaged, I/O, anything else). 0 and 130 (interrupted) are not failures.
fn exit_code(e: &anyhow::Error) -> u8 {
    if e.chain().any(|c| c.is::<server::StoreFailed>()) {
        return server::STORE_FAILED_EXIT;
    }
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
        let file_refused = c.downcast_ref::<SweepError>().is_some() || c.downcast_ref::<Refused>().is_some();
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
        Command::Submit { file, new_revision, conn } => submit(&file, new_revision, &conn).await,
        Command::Retry { sweep, diverged, conn } => retry(&sweep, diverged, &conn).await,
        Command::Status { sweep, json, watch, conn } => watch_status(sweep.as_deref(), json, watch, &conn).await,
        Command::Jobs { sweep, json, conn } => jobs(sweep.as_deref(), json, &conn).await,
        Command::Export { sweep, format, conn } => {
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            out!("{}", report::export(&data, format.into())?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Download { run, out, conn } => {
            let run = JobId(run);
            let files = match &conn.data {
                Some(dir) => run_files::from_store(&read_store_with_nets(dir)?, &run)?,
                None => client::run_files(&mut connect(&conn).await?, &run).await?,
            };
            write_files(&out, &files)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Pareto { sweep, format, metrics, width, boot, conn } => {
            let width = width.map(usize::from).or_else(terminal::stdout_columns);
            let table = TableView::new(&metrics, width)?;
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
            out!("{}", pareto_text(&data, &boot, format.into(), &table)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Compare { sweep, metric, group, groups, a, b, boot, conn } => {
            let what = match (groups, a, b) {
                (Some((a, b)), _, _) => Compared::Groups(a, b),
                (None, Some(a), Some(b)) => Compared::Weights { metric, group, a, b },
                // clap requires A and B unless --groups is given.
                _ => anyhow::bail!("give two weights A B, or --groups A,B"),
            };
            compare(sweep, what, &boot, &conn).await
        }
        Command::Plot { sweep, out, boot, conn } => {
            let data = sweep_data(&conn, sweep.map(SweepId).as_ref(), Detail::Full).await?;
            for f in plots(&data, &boot, &out)? {
                outln!("{}", f.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep { file, local_workers, data, lease_ttl, listen, progress_every, boot } => {
            local_sweep(&file, local_workers, &data, (lease_ttl, listen, progress_every), &boot).await
        }
        Command::Du { data } => du(&data),
        Command::Gc { data } => gc(&data),
        Command::Migrate { data } => migrate(&data),
        Command::Events { conn } => {
            let events = match &conn.data {
                Some(data) => read_store(data)?.event_log(None, usize::MAX)?,
                None => client::events(&mut connect(&conn).await?).await?,
            };
            for e in events {
                // Events before their times were kept have none.
                match e.at {
                    Some(at) => outln!("{} {}", coordinator::output::clock::iso(at), e.text),
                    None => outln!("{}", e.text),
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Health { conn } => {
            no_data(&conn)?;
            outln!("{}", client::health(&conn.endpoint()).await?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Delete { sweep, force, conn } => {
            let n = client::delete(&mut connect(&conn).await?, &SweepId(sweep.clone()), force).await?;
            outln!("sweep {sweep} deleted: {n} jobs");
            Ok(ExitCode::SUCCESS)
        }
        Command::Cancel { sweep, conn } => {
            client::cancel(&mut connect(&conn).await?, &SweepId(sweep.clone())).await?;
            outln!("sweep {sweep} cancelled");
            Ok(ExitCode::SUCCESS)
        }
    }
}

async fn local_sweep(
    file: &Path,
    workers: Option<usize>,
    data: &Path,
    (lease_ttl, listen, progress_every): (Duration, std::net::SocketAddr, Duration),
    boot: &BootArgs,
) -> anyhow::Result<ExitCode> {
    let text = read_sweep_file(file)?;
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
        progress_every,
        listen,
    };
    let stop = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let outcome = local_sweep::run_local(&text, &opts, stop).await?;
    let runs = outcome.results;
    let table = TableView { width: terminal::stdout_columns(), ..TableView::default() };
    out!("{}", pareto_text(&runs, boot, report::Format::Table, &table)?);
    let out = data.join("plots");
    let files = plots(&runs, boot, &out)?;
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
        return Err(Refused(format!("--lease-ttl must be at least 100ms, not {:?}", a.lease_ttl)).into());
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
        hosts: AllowedHosts::new(&a.allowed_host).map_err(|e| Refused(e.to_string()))?,
        min_free_mb: a.min_free_mb,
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
