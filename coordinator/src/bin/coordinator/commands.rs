//! The client and store subcommands' bodies, each a function that reads
//! its flags, calls the library and prints; and the helpers they share
//! (reaching a coordinator or a stopped one's store). `main` dispatches.

use std::path::Path;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context};
use coordinator::analysis::adaptive::Targets;
use coordinator::analysis::aggregate::Report;
use coordinator::analysis::stats;
use coordinator::model::ids::SweepId;
use coordinator::output::report::{self, Format, TableView, UnknownMetric};
use coordinator::output::{disk, status as view};
use coordinator::query::runs::{self, Detail, SweepData};
use coordinator::query::snapshot::{self, Snapshot};
use coordinator::rpc::client;
use coordinator::store::Store;
use std::io::Write as _;

use crate::args::{BootArgs, Conn};

/// `submit`: sends the file and says what the coordinator made of it.
pub async fn submit(file: &Path, new_revision: bool, conn: &Conn) -> anyhow::Result<ExitCode> {
    let text = read_sweep_file(file)?;
    let r = client::submit(&mut connect(conn).await?, text, new_revision).await?;
    let shared = match r.shared {
        0 => String::new(),
        n => format!(" ({n} of them shared with other sweeps, trained once)"),
    };
    match (&r.revised, r.created) {
        (Some(v), _) => outln!(
            "sweep {} revised (revision {}): {} added{shared}, {} kept, {} dropped: {} jobs",
            r.sweep,
            v.number,
            v.added,
            v.kept,
            v.dropped,
            r.jobs
        ),
        (None, true) => outln!("sweep {} submitted: {} jobs{shared}", r.sweep, r.jobs),
        (None, false) => {
            outln!("sweep {} already stored (resubmission is idempotent): {} jobs", r.sweep, r.jobs)
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `retry`: queues a sweep's failed and cancelled runs again.
pub async fn retry(sweep: &str, diverged: bool, conn: &Conn) -> anyhow::Result<ExitCode> {
    let (id, r) = client::retry(&mut connect(conn).await?, sweep, diverged).await?;
    outln!(
        "sweep {id}: {} runs queued again ({} failed, {} cancelled, {} diverged)",
        r.total(),
        r.failed,
        r.cancelled,
        r.diverged
    );
    Ok(ExitCode::SUCCESS)
}

/// `jobs`: every job of a snapshot.
pub async fn jobs(sweep: Option<&str>, json: bool, conn: &Conn) -> anyhow::Result<ExitCode> {
    let s = status(conn, sweep).await?;
    if json {
        outln!("{}", view::jobs_json(&s));
    } else {
        out!("{}", view::jobs_text(&s));
    }
    Ok(ExitCode::SUCCESS)
}

/// What `compare` compares: two weights of one setting group, or two
/// setting groups' fronts.
pub enum Compared {
    /// P(metric at `a` < at `b`) within `group`.
    Weights { metric: &'static str, group: usize, a: f64, b: f64 },
    /// Group `a`'s front against group `b`'s.
    Groups(usize, usize),
}

/// `compare`: two weights' metric, or two setting groups' fronts.
pub async fn compare(sweep: Option<String>, what: Compared, boot: &BootArgs, conn: &Conn) -> anyhow::Result<ExitCode> {
    let data = sweep_data(conn, sweep.map(SweepId).as_ref(), Detail::Metrics).await?;
    let groups = data.group_count();
    let known = |g: usize| -> anyhow::Result<()> {
        if g >= groups {
            let listed: Vec<String> = (0..groups).map(|g| format!("{g}: {}", data.settings.label(g))).collect();
            bail!("sweep {} has no setting group {g} (it has {groups}: {})", data.id, listed.join("; "));
        }
        Ok(())
    };
    match what {
        Compared::Groups(a, b) => {
            known(a)?;
            known(b)?;
            let reports = data.group_reports(boot.bootstrap());
            let c = data
                .compare_groups(&reports, a, b, &boot.bootstrap())
                .context("both groups need at least one seed with a finished front")?;
            out!("{}", coordinator::output::report::comparison_text(&[c]));
        }
        Compared::Weights { metric, group, a, b } => {
            known(group)?;
            let read = sim_core::metric(metric).map(|m| m.read).ok_or_else(|| UnknownMetric(metric.into()))?;
            let data = data.group(group);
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
            outln!("P({metric} at w_j {a} < at w_j {b}) = {p:.3} over {} x {} seeds", x.len(), y.len());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `du`: a store's bytes by kind (a writable open, so that the checkpoint
/// database is counted too).
pub fn du(data: &Path) -> anyhow::Result<ExitCode> {
    let dir = Store::locate(data).with_context(|| format!("opening data directory {}", data.display()))?;
    // The checkpoint database is counted too: a writable open.
    let usage = open_store(&dir)?.usage(&dir).context("reading the store")?;
    out!("{}", disk::du(&usage));
    Ok(ExitCode::SUCCESS)
}

/// `gc`: retires finished runs' checkpoints and removes orphans.
pub fn gc(data: &Path) -> anyhow::Result<ExitCode> {
    let dir = Store::locate(data).with_context(|| format!("opening data directory {}", data.display()))?;
    let done = open_store(&dir)?.collect_garbage().context("collecting")?;
    outln!("{}", disk::collected(&done));
    Ok(ExitCode::SUCCESS)
}

/// `migrate`: upgrades a store of an earlier format in place.
pub fn migrate(data: &Path) -> anyhow::Result<ExitCode> {
    let dir = Store::locate(data).with_context(|| format!("opening data directory {}", data.display()))?;
    let store = open_store(&dir)?;
    outln!("{}", disk::upgraded(&dir, store.upgraded()));
    Ok(ExitCode::SUCCESS)
}

/// `status`: one snapshot, or (`--watch`) one every 2 s until no job is open.
pub async fn watch_status(sweep: Option<&str>, json: bool, watch: bool, conn: &Conn) -> anyhow::Result<ExitCode> {
    loop {
        let s = status(conn, sweep).await?;
        if json {
            outln!("{}", view::to_json(&s));
        } else {
            // Watching in a terminal redraws in place: home, then clear.
            if watch && std::io::IsTerminal::is_terminal(&std::io::stdout()) {
                out!("\x1b[H\x1b[2J");
            }
            out!("{}", view::status_text(&s));
        }
        if !watch || !s.any_open() {
            return Ok(ExitCode::SUCCESS);
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
    }
}

pub fn aggregate(data: &SweepData, boot: &BootArgs) -> (Report, Option<Targets>) {
    data.report(boot.bootstrap())
}

/// The figures of a sweep into `out`; a sweep with a [grid] gets each
/// setting group's in `out/group-<n>`.
pub fn plots(data: &SweepData, boot: &BootArgs, out: &Path) -> anyhow::Result<Vec<std::path::PathBuf>> {
    if data.settings.is_empty() {
        return Ok(coordinator::output::plot::plot_all(data, &aggregate(data, boot).0, out)?);
    }
    let mut files = Vec::new();
    for g in 0..data.group_count() {
        let group = SweepData { name: format!("{} [{}]", data.name, data.settings.label(g)), ..data.group(g) };
        let dir = out.join(format!("group-{g}"));
        files.extend(coordinator::output::plot::plot_all(&group, &aggregate(&group, boot).0, &dir)?);
    }
    Ok(files)
}

/// `pareto`'s output: the report, or, for a sweep with a [grid], each
/// setting group's and the hypervolume difference of each against the first.
pub fn pareto_text(data: &SweepData, boot: &BootArgs, format: Format, table: &TableView) -> anyhow::Result<String> {
    if data.settings.is_empty() {
        let (report, targets) = aggregate(data, boot);
        return Ok(report::pareto(&report, targets.as_ref(), format, table)?);
    }
    let reports = data.group_reports(boot.bootstrap());
    let comparisons = data.comparisons(&reports, &boot.bootstrap());
    Ok(report::pareto_groups(&reports, &comparisons, format, table)?)
}

pub fn open_store(dir: &Path) -> anyhow::Result<Store> {
    Store::open(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// The store of a stopped coordinator, for the commands that only read it.
pub fn read_store(dir: &Path) -> anyhow::Result<Store> {
    Store::open_existing(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// [`read_store`] with its checkpoint database, for `download`.
pub fn read_store_with_nets(dir: &Path) -> anyhow::Result<Store> {
    Store::open_existing_with_nets(dir).with_context(|| format!("opening data directory {}", dir.display()))
}

/// Refuses `--data` for the subcommands that need a running coordinator.
pub fn no_data(conn: &Conn) -> anyhow::Result<()> {
    if conn.data.is_some() {
        bail!("this command needs a running coordinator; --data serves status, jobs, events, pareto, export, compare, plot and download");
    }
    Ok(())
}

pub async fn connect(conn: &Conn) -> anyhow::Result<client::Client> {
    no_data(conn)?;
    Ok(client::connect(&conn.endpoint()).await?)
}

/// A status snapshot, from `--data` or over gRPC.
pub async fn status(conn: &Conn, sweep: Option<&str>) -> anyhow::Result<Snapshot> {
    let sweep = sweep.map(SweepId::from);
    if let Some(dir) = &conn.data {
        return Ok(snapshot::from_store(&read_store(dir)?, sweep.as_ref())?);
    }
    Ok(client::status(&mut connect(conn).await?, sweep.as_ref()).await?)
}

/// Writes `files` into `out`; a name that is not a plain file name is
/// refused before anything is written.
pub fn write_files(out: &Path, files: &[(String, Vec<u8>)]) -> anyhow::Result<()> {
    if let Some((bad, _)) = files.iter().find(|(n, _)| Path::new(n).file_name() != Some(std::ffi::OsStr::new(n))) {
        bail!("the coordinator sent a file named {bad:?}, which is no plain file name");
    }
    std::fs::create_dir_all(out).with_context(|| format!("making {}", out.display()))?;
    for (name, bytes) in files {
        let path = out.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        outln!("{}", path.display());
    }
    Ok(())
}

/// A sweep's runs, from `--data` or over gRPC; a note on stderr for each
/// run left out because what is stored of it does not decode.
pub async fn sweep_data(conn: &Conn, sweep: Option<&SweepId>, detail: Detail) -> anyhow::Result<SweepData> {
    let data = match &conn.data {
        Some(dir) => runs::from_store(&read_store(dir)?, sweep, detail)?,
        None => client::sweep_data(&mut connect(conn).await?, sweep, detail).await?,
    };
    let mut err = std::io::stderr().lock();
    for note in data.notes() {
        let _ = writeln!(err, "note: {note}");
    }
    Ok(data)
}

/// A request refused as given (exit 2), for what the binary checks itself.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// A sweep file's text, read no further than the limit of a sweep file
/// (`submit /dev/zero` must not fill memory); one over it, or not UTF-8,
/// is refused.
pub fn read_sweep_file(file: &Path) -> anyhow::Result<String> {
    use std::io::Read;
    let limit = coordinator::model::sweep_file::MAX_FILE_BYTES;
    let mut bytes = Vec::new();
    std::fs::File::open(file)
        .and_then(|f| f.take(limit as u64 + 1).read_to_end(&mut bytes))
        .with_context(|| format!("reading {}", file.display()))?;
    if bytes.len() > limit {
        return Err(Refused(format!("{} is over {limit} bytes, the limit of a sweep file", file.display())).into());
    }
    String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        Refused(format!("{} is not UTF-8 text (byte {at}); save it as UTF-8", file.display())).into()
    })
}
