//! Exact, incremental checkpoints of a training job on disk.
//!
//! Layout under the checkpoint directory:
//! - `replay-<start>-<end>.safetensors`: the transitions pushed at indices
//!   `start..end`, one tensor per column. Each checkpoint writes only the
//!   rows added since the previous one; the replay is rebuilt by replaying
//!   the chunks in order.
//! - `ckpt-<step>/nets.safetensors`: the four networks and both optimizers'
//!   moments, as flat `f32` tensors (TD3 adds its second critic, its
//!   target and their moments).
//! - `ckpt-<step>/state.json`: everything else (spec, counters, Adam steps,
//!   the agent's RNG, the whole env with its RNG, the current observation,
//!   the training records), with floats written to round-trip exactly.
//! - `LATEST`: the name of the newest complete checkpoint, replaced
//!   atomically (write, fsync, rename) only after that checkpoint is whole,
//!   so a crash mid-write leaves the previous one in force.
//!
//! This module is the one owner of that layout: `worker join` uploads with
//! [`files_since`] and installs a downloaded checkpoint with [`install`],
//! and the coordinator's store checks names with [`FileKind::of`].

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sim_core::{MergeEnv, Observation, STATE_DIM};

use crate::agent::Ddpg;
use crate::config::JobSpec;
use crate::mlp::Mlp;
use crate::record::EpisodeRecord;
use crate::replay::ReplayChunk;

/// Format version of `state.json`; a different one is refused.
pub const FORMAT: u32 = 1;

/// The file naming the newest complete checkpoint.
pub const LATEST: &str = "LATEST";
/// The networks and optimizer moments, inside a `ckpt-<step>` directory.
pub const NETS_FILE: &str = "nets.safetensors";
/// Everything else, inside a `ckpt-<step>` directory.
pub const STATE_FILE: &str = "state.json";
/// The tensor of a replay chunk that lists the rows whose next state is
/// stored (`u32`); the other rows' next state is the following row's state.
const NEXT_ROWS: &str = "s_next_rows";
/// TD3's second critic and its target, in the nets file.
pub const CRITIC2: &str = "critic2";
/// See [`CRITIC2`].
pub const CRITIC2_TARGET: &str = "critic2_target";
/// The prefix of replay chunk files.
const REPLAY_PREFIX: &str = "replay-";

/// The directory of the checkpoint of `step`.
pub fn ckpt_dir_name(step: u64) -> String {
    format!("ckpt-{step:012}")
}

/// The file of the replay rows pushed at `start..end`.
pub fn replay_file_name(start: u64, end: u64) -> String {
    format!("{REPLAY_PREFIX}{start:012}-{end:012}.safetensors")
}

/// What a checkpoint file is, told from its name relative to the
/// checkpoint directory. Only names this module writes are recognised, so
/// a name with a path in it (`..`, `/`) is none of these.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// `replay-<start>-<end>.safetensors`.
    Replay {
        /// First push index.
        start: u64,
        /// One past the last.
        end: u64,
    },
    /// `ckpt-<step>/nets.safetensors`.
    Nets {
        /// Its step.
        step: u64,
    },
    /// `ckpt-<step>/state.json`.
    State {
        /// Its step.
        step: u64,
    },
}

impl FileKind {
    /// The kind of `name`, if it is a name this module writes.
    pub fn of(name: &str) -> Option<Self> {
        if let Some(range) = name.strip_prefix(REPLAY_PREFIX).and_then(|n| n.strip_suffix(".safetensors")) {
            let (a, b) = range.split_once('-')?;
            let (start, end) = (a.parse().ok()?, b.parse().ok()?);
            return (replay_file_name(start, end) == name && start < end).then_some(Self::Replay { start, end });
        }
        let (dir, base) = name.split_once('/')?;
        let step = dir.strip_prefix("ckpt-")?.parse().ok()?;
        if ckpt_dir_name(step) != dir {
            return None;
        }
        match base {
            NETS_FILE => Some(Self::Nets { step }),
            STATE_FILE => Some(Self::State { step }),
            _ => None,
        }
    }

    /// The name of a file of this kind.
    pub fn name(self) -> String {
        match self {
            Self::Replay { start, end } => replay_file_name(start, end),
            Self::Nets { step } => format!("{}/{NETS_FILE}", ckpt_dir_name(step)),
            Self::State { step } => format!("{}/{STATE_FILE}", ckpt_dir_name(step)),
        }
    }
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file could not be read or written.
    #[error("checkpoint I/O on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// There is no complete checkpoint in the directory.
    #[error("no checkpoint in {0} (no LATEST file)")]
    Missing(PathBuf),
    /// A file is not what this version writes.
    #[error("checkpoint {path} is corrupt or incompatible: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The non-tensor part of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct State {
    /// [`FORMAT`] of the writer.
    pub format: u32,
    /// The job.
    pub spec: JobSpec,
    /// Training steps done.
    pub step: u64,
    /// The actor optimizer's step count.
    pub actor_adam_t: u64,
    /// The critic optimizer's step count.
    pub critic_adam_t: u64,
    /// The agent's RNG (noise and sampling).
    pub agent_rng: ChaCha8Rng,
    /// The training env, its RNG and its running episode included.
    pub env: MergeEnv,
    /// The observation the next step acts on, `None` between episodes.
    pub obs: Option<Observation>,
    /// Training records so far.
    pub records: Vec<EpisodeRecord>,
    /// Replay pushes covered by this checkpoint.
    pub replay_pushed: u64,
}

impl State {
    /// The state of a job that has not trained yet: step 0, no records,
    /// between episodes.
    pub fn fresh(spec: &JobSpec, agent_rng: ChaCha8Rng, env: MergeEnv) -> Self {
        Self {
            format: FORMAT,
            spec: spec.clone(),
            step: 0,
            actor_adam_t: 0,
            critic_adam_t: 0,
            agent_rng,
            env,
            obs: None,
            records: Vec::new(),
            replay_pushed: 0,
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_owned(), source }
}

fn corrupt(path: &Path, reason: impl ToString) -> CheckpointError {
    CheckpointError::Corrupt { path: path.to_owned(), reason: reason.to_string() }
}

fn flat(v: &[f32]) -> candle_core::Result<Tensor> {
    Tensor::from_slice(v, v.len(), &Device::Cpu)
}

/// Writes `map` to `path`. A failed write is an I/O error (a full disk,
/// say), which is the worker's fault, not the checkpoint's: safetensors
/// wraps it, so it is found in the error's chain.
fn save_tensors(map: &HashMap<String, Tensor>, path: &Path) -> Result<(), CheckpointError> {
    candle_core::safetensors::save(map, path).map_err(|e| match io_in(&e) {
        Some(source) => CheckpointError::Io { path: path.to_owned(), source },
        None => corrupt(path, e),
    })
}

/// The I/O error inside `e`, if any, as one of our own.
fn io_in(e: &candle_core::Error) -> Option<std::io::Error> {
    use candle_core::Error as E;
    let own = |io: &std::io::Error| Some(std::io::Error::new(io.kind(), io.to_string()));
    match e {
        E::Io(io) | E::SafeTensor(safetensors::SafeTensorError::IoError(io)) => own(io),
        E::Context { inner, .. } | E::WithPath { inner, .. } | E::WithBacktrace { inner, .. } => io_in(inner),
        _ => None,
    }
}

fn column(map: &HashMap<String, Tensor>, name: &str, path: &Path) -> Result<Vec<f32>, CheckpointError> {
    let t = map.get(name).ok_or_else(|| corrupt(path, format!("tensor `{name}` is missing")))?;
    t.flatten_all().and_then(|t| t.to_vec1()).map_err(|e| corrupt(path, e))
}

/// Writes a checkpoint of `agent` and `state` into `dir`, then points
/// `LATEST` at it. Only the replay rows pushed since `state`'s previous
/// checkpoint (`since`) are written.
pub fn save(dir: &Path, agent: &Ddpg, state: &State, since: u64) -> Result<(), CheckpointError> {
    fs::create_dir_all(dir).map_err(io(dir))?;
    let chunk = agent.replay.chunk_since(since);
    let end = agent.replay.pushed();
    if end > chunk.start {
        let path = dir.join(replay_file_name(chunk.start, end));
        // A next state is stored only where it is not the next row's state.
        let (next_rows, next) = chunk.sparse_next();
        let map: candle_core::Result<HashMap<String, Tensor>> =
            [("s", &chunk.s), ("u", &chunk.u), ("r", &chunk.r), ("terminated", &chunk.terminated), ("s_next", &next)]
                .into_iter()
                .map(|(k, v)| Ok((k.to_owned(), flat(v)?)))
                .chain([
                    Tensor::from_slice(&next_rows, next_rows.len(), &Device::Cpu).map(|t| (NEXT_ROWS.to_owned(), t))
                ])
                .collect();
        save_tensors(&map.map_err(|e| corrupt(&path, e))?, &path)?;
    }

    let ckpt = dir.join(ckpt_dir_name(state.step));
    fs::create_dir_all(&ckpt).map_err(io(&ckpt))?;
    let nets = ckpt.join(NETS_FILE);
    let mut tensors: Vec<(&str, &[f32])> = vec![
        ("actor", agent.actor.params()),
        ("critic", agent.critic.params()),
        ("actor_target", agent.actor_target.params()),
        ("critic_target", agent.critic_target.params()),
        ("actor_adam_m", &agent.actor_opt.m),
        ("actor_adam_v", &agent.actor_opt.v),
        ("critic_adam_m", &agent.critic_opt.m),
        ("critic_adam_v", &agent.critic_opt.v),
    ];
    if let Some(twin) = &agent.twin {
        tensors.extend([
            (CRITIC2, twin.critic.params()),
            (CRITIC2_TARGET, twin.critic_target.params()),
            ("critic2_adam_m", &twin.critic_opt.m),
            ("critic2_adam_v", &twin.critic_opt.v),
        ]);
    }
    let map: candle_core::Result<HashMap<String, Tensor>> =
        tensors.into_iter().map(|(k, v)| Ok((k.to_owned(), flat(v)?))).collect();
    save_tensors(&map.map_err(|e| corrupt(&nets, e))?, &nets)?;
    let state_path = ckpt.join(STATE_FILE);
    let json = serde_json::to_vec(state).map_err(|e| corrupt(&state_path, e))?;
    write_synced(&state_path, &json)?;
    point_latest(dir, state.step)
}

/// Points `LATEST` at the checkpoint of `step`, atomically: a reader sees
/// the previous checkpoint or this one, never a torn name.
fn point_latest(dir: &Path, step: u64) -> Result<(), CheckpointError> {
    let tmp = dir.join(format!("{LATEST}.tmp"));
    write_synced(&tmp, ckpt_dir_name(step).as_bytes())?;
    let latest = dir.join(LATEST);
    fs::rename(&tmp, &latest).map_err(io(&latest))
}

/// The files of the checkpoint of `step` in `dir`, as `(name relative to
/// dir, bytes)`: the replay chunks lying inside pushes `from..to`, in
/// order, then the nets and the state. This is what a worker uploads.
pub fn files_since(dir: &Path, step: u64, from: u64, to: u64) -> Result<Vec<(String, Vec<u8>)>, CheckpointError> {
    let mut files = Vec::new();
    for (path, start, end) in replay_chunks(dir)? {
        if start >= from && end <= to {
            let bytes = fs::read(&path).map_err(io(&path))?;
            files.push((FileKind::Replay { start, end }.name(), bytes));
        }
    }
    for kind in [FileKind::Nets { step }, FileKind::State { step }] {
        let path = dir.join(kind.name());
        files.push((kind.name(), fs::read(&path).map_err(io(&path))?));
    }
    Ok(files)
}

/// Why a set of file names is not one checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// A name this layout does not write, or of another step.
    #[error("`{name}` is not a file of the checkpoint of step {step}")]
    Foreign {
        /// The name.
        name: String,
        /// The checkpoint's step.
        step: u64,
    },
    /// The nets or the state is missing.
    #[error("the checkpoint of step {0} lacks its {NETS_FILE} or {STATE_FILE}")]
    Incomplete(u64),
}

/// Checks that `names` are one checkpoint of `step`: replay chunks, and
/// the nets and state of that step. Any other name (one with a path in it
/// included) is refused.
pub fn check_files<'a>(step: u64, names: impl IntoIterator<Item = &'a str>) -> Result<(), LayoutError> {
    let mut has = (false, false);
    for name in names {
        match check_name(step, name)? {
            FileKind::Replay { .. } => {}
            FileKind::Nets { .. } => has.0 = true,
            FileKind::State { .. } => has.1 = true,
        }
    }
    if has != (true, true) {
        return Err(LayoutError::Incomplete(step));
    }
    Ok(())
}

/// What file `name` is in a checkpoint of `step`, if it is one
/// ([`check_files`] checks the whole set): a receiver checks each name as
/// it arrives, before it stores the file's bytes.
pub fn check_name(step: u64, name: &str) -> Result<FileKind, LayoutError> {
    match FileKind::of(name) {
        Some(k @ FileKind::Replay { .. }) => Ok(k),
        Some(k @ (FileKind::Nets { step: s } | FileKind::State { step: s })) if s == step => Ok(k),
        _ => Err(LayoutError::Foreign { name: name.to_owned(), step }),
    }
}

/// Installs a checkpoint received as `(name, bytes)` files into `dir` and
/// points `LATEST` at `step`, after every file is written and synced. Only
/// names of this layout are accepted, so nothing is written outside `dir`.
pub fn install(dir: &Path, step: u64, files: &[(String, Vec<u8>)]) -> Result<(), CheckpointError> {
    check_files(step, files.iter().map(|(name, _)| name.as_str())).map_err(|e| corrupt(dir, e))?;
    for (name, bytes) in files {
        let path = dir.join(name);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(io(parent))?;
        }
        write_synced(&path, bytes)?;
    }
    point_latest(dir, step)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// Loads the newest complete checkpoint in `dir`.
pub fn load(dir: &Path) -> Result<(Ddpg, State), CheckpointError> {
    let latest = dir.join(LATEST);
    if !latest.exists() {
        return Err(CheckpointError::Missing(dir.to_owned()));
    }
    let name = fs::read_to_string(&latest).map_err(io(&latest))?;
    let ckpt = dir.join(name.trim());
    let state_path = ckpt.join(STATE_FILE);
    let bytes = fs::read(&state_path).map_err(io(&state_path))?;
    let state: State = serde_json::from_slice(&bytes).map_err(|e| corrupt(&state_path, e))?;
    if state.format != FORMAT {
        return Err(corrupt(&state_path, format!("format {} (this worker reads {FORMAT})", state.format)));
    }
    // Sizes come from the file: check them before allocating nets for them.
    state.spec.validate().map_err(|e| corrupt(&state_path, e))?;

    let mut agent = Ddpg::new(state.spec.ddpg.clone(), &state.spec.env_config(), 0);
    let nets_path = ckpt.join(NETS_FILE);
    let nets = candle_core::safetensors::load(&nets_path, &Device::Cpu).map_err(|e| corrupt(&nets_path, e))?;
    let net = |name: &str, like: &Mlp| -> Result<Mlp, CheckpointError> {
        Mlp::from_params(like.dims(), column(&nets, name, &nets_path)?)
            .ok_or_else(|| corrupt(&nets_path, format!("`{name}` has the wrong size")))
    };
    agent.actor = net("actor", &agent.actor)?;
    agent.critic = net("critic", &agent.critic)?;
    agent.actor_target = net("actor_target", &agent.actor)?;
    agent.critic_target = net("critic_target", &agent.critic)?;
    let moments = |name: &str, n: usize| -> Result<Vec<f32>, CheckpointError> {
        let v = column(&nets, name, &nets_path)?;
        if v.len() == n {
            Ok(v)
        } else {
            Err(corrupt(&nets_path, format!("`{name}` has the wrong size")))
        }
    };
    agent.actor_opt.m = moments("actor_adam_m", agent.actor.params().len())?;
    agent.actor_opt.v = moments("actor_adam_v", agent.actor.params().len())?;
    agent.critic_opt.m = moments("critic_adam_m", agent.critic.params().len())?;
    agent.critic_opt.v = moments("critic_adam_v", agent.critic.params().len())?;
    agent.actor_opt.t = state.actor_adam_t;
    agent.critic_opt.t = state.critic_adam_t;
    if let Some(twin) = &mut agent.twin {
        twin.critic = net(CRITIC2, &twin.critic)?;
        twin.critic_target = net(CRITIC2_TARGET, &twin.critic)?;
        twin.critic_opt.m = moments("critic2_adam_m", twin.critic.params().len())?;
        twin.critic_opt.v = moments("critic2_adam_v", twin.critic.params().len())?;
        // The two critics step together.
        twin.critic_opt.t = state.critic_adam_t;
    }
    agent.rng = state.agent_rng.clone();

    for (path, start, end) in replay_chunks(dir)? {
        if end > state.replay_pushed {
            continue; // written by a later checkpoint that never completed
        }
        let map = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| corrupt(&path, e))?;
        let s = column(&map, "s", &path)?;
        let stored = column(&map, "s_next", &path)?;
        // Chunks written before next states were stored sparsely hold all.
        let s_next = match map.get(NEXT_ROWS) {
            Some(rows) => {
                let rows: Vec<u32> = rows.flatten_all().and_then(|t| t.to_vec1()).map_err(|e| corrupt(&path, e))?;
                ReplayChunk::dense_next(&s, &rows, &stored)
                    .ok_or_else(|| corrupt(&path, "stored next states do not fit the states"))?
            }
            None => stored,
        };
        let chunk = ReplayChunk {
            start,
            s,
            u: column(&map, "u", &path)?,
            r: column(&map, "r", &path)?,
            terminated: column(&map, "terminated", &path)?,
            s_next,
        };
        if chunk.u.len() as u64 != end - start || chunk.s.len() != chunk.u.len() * STATE_DIM {
            return Err(corrupt(&path, "row count does not match the file name"));
        }
        if !agent.replay.apply(&chunk) {
            return Err(corrupt(&path, "replay chunk does not follow the previous one"));
        }
    }
    if agent.replay.pushed() != state.replay_pushed {
        return Err(corrupt(
            dir,
            format!("replay holds {} pushes, expected {}", agent.replay.pushed(), state.replay_pushed),
        ));
    }
    Ok((agent, state))
}

/// The replay chunk files in `dir`, sorted by start.
fn replay_chunks(dir: &Path) -> Result<Vec<(PathBuf, u64, u64)>, CheckpointError> {
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(io(dir))? {
        let path = entry.map_err(io(dir))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        if !name.starts_with(REPLAY_PREFIX) {
            continue;
        }
        let Some(FileKind::Replay { start, end }) = FileKind::of(name) else {
            return Err(corrupt(&path, "replay chunk name is not replay-<start>-<end>.safetensors"));
        };
        out.push((path, start, end));
    }
    out.sort_by_key(|&(_, start, _)| start);
    Ok(out)
}

#[cfg(test)]
mod tests;
