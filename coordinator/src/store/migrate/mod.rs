//! The one place that knows the layouts of earlier releases: a store of
//! format 1 is upgraded to [`super::FORMAT`] in place when it is opened for
//! writing (`serve`, `sweep`, `gc` or `coordinator migrate`), and the rest
//! of the store reads only the current layout. A read-only command refuses
//! a format 1 store and names the upgrade ([`StoreError::Outdated`]).
//!
//! Format 1 covers every release before the bump, so a store of it may hold
//! any of these, each rewritten here:
//!
//! - a `results` value holding the whole result (records and traces too),
//!   from before records and traces had trees of their own;
//! - training records as JSON, from before they were packed
//!   ([`super::records`]);
//! - checkpoints of the first layout: `<job>/step` as the head, the nets
//!   and state under `<job>/` by their base names, replay chunks under
//!   `<job>/`. They become attempt 0's files, committed by a
//!   `<job>/head`, as the current layout keeps every attempt's;
//! - checkpoint bytes inline in the metadata store, from before the
//!   checkpoint database: moved into it, a pointer left in their place;
//! - the checkpoint database in `checkpoints/` itself, from before its
//!   generations: moved to `checkpoints/gen-000001/`.
//!
//! Every step is idempotent and each value is rewritten in one change, so
//! an upgrade a crash cuts short is finished by the next open; the format
//! marker changes only after everything else is durable. Bytes move into
//! the checkpoint database and are flushed there before the pointers to
//! them are committed, as every checkpoint is written.

use std::path::Path;

use sled::IVec;
use worker::checkpoint::FileKind;
use worker::EpisodeRecord;

use super::change::{Change, Tree};
use super::checkpoints::{job_prefix, scope, CheckpointHead};
use super::{bulk, enc, records, Store, StoreError, StoredResult, FORMAT};
use crate::model::ids::{Attempt, JobId};
use crate::store::bulk::Pointer;

/// The marker of the format this module upgrades.
pub(super) const FORMAT_1: &str = "mergesweep-coordinator/1";

/// The attempt that the first layout's checkpoint files become: no real
/// attempt has it (they count from 1), so no lease can stage over them.
const FIRST_LAYOUT: Attempt = Attempt(0);

/// What an upgrade rewrote, for the log.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Upgraded {
    /// Results split into metrics, records and traces.
    pub results: usize,
    /// Records packed.
    pub records: usize,
    /// Jobs whose first-layout checkpoint moved under attempt 0.
    pub heads: usize,
    /// Checkpoint files moved into the checkpoint database.
    pub files: usize,
    /// Whether the checkpoint database moved into its first generation.
    pub generation: bool,
}

fn access(path: &Path, e: &std::io::Error) -> StoreError {
    StoreError::Access { path: path.display().to_string(), reason: e.to_string() }
}

/// Before the checkpoint database opens: one kept in `checkpoints/` itself
/// moves into `checkpoints/gen-000001/`, by two renames of whole
/// directories, each atomic; a crash between them leaves `checkpoints.gen0`,
/// which the next call finishes moving. Generation 1 with no `CURRENT` is
/// what a new database looks like, so the open that follows points at it.
pub(super) fn checkpoint_dir(store: &Path) -> Result<bool, StoreError> {
    let root = store.join(bulk::DIR);
    let aside = store.join(format!("{}.gen0", bulk::DIR));
    let moved = root.join("conf").is_file() && !root.join("CURRENT").exists();
    if moved {
        std::fs::rename(&root, &aside).map_err(|e| access(&root, &e))?;
    }
    if !aside.exists() {
        return Ok(false);
    }
    std::fs::create_dir_all(&root).map_err(|e| access(&root, &e))?;
    std::fs::rename(&aside, root.join("gen-000001")).map_err(|e| access(&aside, &e))?;
    for dir in [&root, store] {
        std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(|e| access(dir, &e))?;
    }
    Ok(true)
}

/// Rewrites every value of format 1 in `store` (both databases open), then
/// marks it of the current format, durably.
pub(super) fn upgrade(store: &Store, generation: bool) -> Result<Upgraded, StoreError> {
    let mut done = Upgraded { generation, ..Upgraded::default() };
    done.results = split_results(store)?;
    done.records = pack_records(store)?;
    done.heads = first_layout_heads(store)?;
    done.files = inline_files(store)?;
    store.flush()?;
    store.meta.insert("format", FORMAT)?;
    store.flush()?;
    tracing::info!(?done, "store upgraded from {FORMAT_1} to {FORMAT}");
    Ok(done)
}

/// A `results` value of the first layout: the whole result.
#[derive(serde::Deserialize)]
struct WholeResult {
    metrics: sim_core::RunMetrics,
    #[serde(default)]
    records: Option<Vec<EpisodeRecord>>,
    #[serde(default)]
    traces_json: Option<String>,
}

fn corrupt(tree: &'static str, key: &[u8], e: impl std::fmt::Display) -> StoreError {
    StoreError::Corrupt { tree, reason: format!("{}: {e}", String::from_utf8_lossy(key)) }
}

fn split_results(store: &Store) -> Result<usize, StoreError> {
    let mut n = 0;
    for kv in store.results.iter() {
        let (key, value) = kv?;
        let whole: WholeResult = serde_json::from_slice(&value).map_err(|e| corrupt("results", &key, e))?;
        if whole.records.is_none() && whole.traces_json.is_none() {
            continue;
        }
        // A tree's own value, where there is one, is the newer.
        let mut c = Change::default();
        if let Some(r) = whole.records.filter(|_| !store.records.contains_key(&key).unwrap_or(false)) {
            c.put(Tree::Records, &key, records::pack(&r));
        }
        if let Some(t) = whole.traces_json.filter(|_| !store.traces.contains_key(&key).unwrap_or(false)) {
            c.put(Tree::Traces, &key, t.into_bytes());
        }
        c.put(Tree::Results, &key, enc(&StoredResult { metrics: whole.metrics, spark: vec![] }));
        store.apply(&c)?;
        n += 1;
    }
    Ok(n)
}

fn pack_records(store: &Store) -> Result<usize, StoreError> {
    let mut n = 0;
    for kv in store.records.iter() {
        let (key, value) = kv?;
        if records::is_packed(&value) {
            continue;
        }
        let r: Vec<EpisodeRecord> = serde_json::from_slice(&value).map_err(|e| corrupt("records", &key, e))?;
        let mut c = Change::default();
        c.put(Tree::Records, &key, records::pack(&r));
        store.apply(&c)?;
        n += 1;
    }
    Ok(n)
}

/// A checkpoint file's bytes from a value of either kind.
fn bytes_of(store: &Store, key: &[u8], value: &[u8]) -> Result<Vec<u8>, StoreError> {
    match Pointer::decode(value) {
        Some(pointer) => store.bulk()?.get(key, pointer),
        None => Ok(value.to_vec()),
    }
}

/// Moves each first-layout checkpoint (`<job>/step`) under attempt 0 with a
/// head, its files re-keyed in the checkpoint database.
fn first_layout_heads(store: &Store) -> Result<usize, StoreError> {
    let steps: Vec<(IVec, IVec)> = store
        .checkpoints
        .iter()
        .filter(|kv| kv.as_ref().map_or(true, |(k, _)| k.ends_with(b"/step")))
        .collect::<Result<_, _>>()?;
    let bulk = store.bulk()?;
    for (key, value) in &steps {
        let job = JobId(String::from_utf8_lossy(&key[..key.len() - b"/step".len()]).into_owned());
        let step = u64::from_be_bytes(value.as_ref().try_into().map_err(|_| corrupt("checkpoints", key, "bad step"))?);
        let (old, new) = (job_prefix(&job), scope(&job, FIRST_LAYOUT));
        let mut moves = Vec::new();
        for kv in store.replay.scan_prefix(format!("{old}replay-").as_bytes()) {
            let (k, v) = kv?;
            let name = String::from_utf8_lossy(&k[old.len()..]).into_owned();
            moves.push((Tree::Replay, k, v, format!("{new}{name}")));
        }
        for kind in [FileKind::Nets { step }, FileKind::State { step }] {
            let name = kind.name();
            let base = name.rsplit('/').next().unwrap_or_default();
            let k = IVec::from(format!("{old}{base}").as_bytes());
            if let Some(v) = store.checkpoints.get(&k)? {
                moves.push((Tree::Checkpoints, k, v, format!("{new}{name}")));
            }
        }
        let mut c = Change::default();
        let mut gone = Vec::new();
        for (tree, k, v, to) in moves {
            let bytes = bytes_of(store, &k, &v)?;
            c.put(tree, to.clone().into_bytes(), bulk.put(to.as_bytes(), &bytes)?);
            c.remove(tree, &k);
            if Pointer::decode(&v).is_some() {
                gone.push(k.to_vec());
            }
        }
        bulk.flush()?;
        c.put(
            Tree::Checkpoints,
            format!("{job}/head").into_bytes(),
            enc(&CheckpointHead { attempt: FIRST_LAYOUT, step }),
        );
        c.remove(Tree::Checkpoints, key);
        store.apply(&c)?;
        store.forget(gone);
    }
    Ok(steps.len())
}

/// Moves every checkpoint file whose bytes sit in the metadata store into
/// the checkpoint database.
fn inline_files(store: &Store) -> Result<usize, StoreError> {
    let bulk = store.bulk()?;
    let mut n = 0;
    for (tree, db) in [(Tree::Replay, &store.replay), (Tree::Checkpoints, &store.checkpoints)] {
        for kv in db.iter() {
            let (k, v) = kv?;
            if k.ends_with(b"/head") || Pointer::decode(&v).is_some() {
                continue;
            }
            let pointer = bulk.put(&k, &v.to_vec())?;
            bulk.flush()?;
            let mut c = Change::default();
            c.put(tree, &k, pointer);
            store.apply(&c)?;
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests;
