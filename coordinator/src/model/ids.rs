//! Typed identifiers, so a job id can never be passed where a sweep id is
//! expected. All are plain strings on the wire and in the store.

use std::fmt;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use worker::{DdpgConfig, JobSpec};

/// Milliseconds since the Unix epoch.
pub type Millis = u64;

macro_rules! string_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub String);

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                // `pad`, so that table columns (`{:<20}`) apply.
                f.pad(&self.0)
            }
        }

        impl From<&str> for $name {
            fn from(s: &str) -> Self {
                Self(s.to_owned())
            }
        }
    };
}

string_id!(
    /// A sweep: a hash of its canonical content, so resubmitting the same
    /// sweep finds the same id.
    SweepId
);
string_id!(
    /// A job, which is a run: its [`RunKey`], so the same content is the
    /// same run in any sweep; `<sweep>-<index>` in sweeps stored before
    /// runs were shared.
    JobId
);
string_id!(
    /// A registered worker.
    WorkerId
);
string_id!(
    /// What decides a run's result, hashed: its resolved env (with its
    /// `w_j`), DDPG config, budgets, seed and result version (16 hex
    /// digits). Runs with one key are one run.
    RunKey
);

/// Lowercase hex of `bytes`: the digits of content ids and digests.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The number of a job's lease: 1 for the first, and up by one for every
/// new lease. Reports carry it, so a superseded attempt is recognised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Attempt(pub u32);

impl fmt::Display for Attempt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.0, f)
    }
}

/// Longest id a client may name (sweep ids are 12 hex digits, job ids
/// 16, or, in sweeps stored before runs were shared, a sweep id, `-` and
/// 4 or more digits).
pub const MAX_ID: usize = 64;

/// Whether a client's `id` may be an id at all: short, and of letters,
/// digits and `-` only. Checked before any lookup.
pub fn plausible_id(id: &str) -> bool {
    !id.is_empty() && id.len() <= MAX_ID && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

/// A client named something that cannot be an id: one message for gRPC
/// and HTTP alike, showing at most [`MAX_ID`] characters of it.
#[derive(Debug, thiserror::Error)]
#[error("invalid `{field}`: {shown:?} is no {kind} id (e.g. {example})")]
pub struct ImplausibleId {
    field: String,
    shown: String,
    kind: &'static str,
    example: &'static str,
}

/// `id` as the client sent it in `field`, if [`plausible_id`].
fn checked(field: &str, id: String, kind: &'static str, example: &'static str) -> Result<String, ImplausibleId> {
    if plausible_id(&id) {
        return Ok(id);
    }
    Err(ImplausibleId { field: field.to_owned(), shown: id.chars().take(MAX_ID).collect(), kind, example })
}

impl SweepId {
    /// A sweep id a client named in `field`, checked before any lookup.
    pub fn from_client(field: &str, id: String) -> Result<Self, ImplausibleId> {
        checked(field, id, "sweep", "5beb16f83e32").map(Self)
    }
}

impl JobId {
    /// A run id a client named in `field`, checked before any lookup.
    pub fn from_client(field: &str, id: String) -> Result<Self, ImplausibleId> {
        checked(field, id, "run", "5beb16f83e32-0000").map(Self)
    }

    /// The id of the run of key `key`.
    pub fn of_key(key: &RunKey) -> Self {
        Self(key.0.clone())
    }

    /// The id of job `index` of `sweep`, in sweeps stored before runs were
    /// shared.
    pub fn of(sweep: &SweepId, index: usize) -> Self {
        Self(format!("{sweep}-{index:04}"))
    }
}

/// What a run's key hashes: everything that decides its result, and
/// nothing else (`checkpoint_every` does not, as resume is bit-identical).
#[derive(Serialize)]
struct Content {
    version: u32,
    seed: u64,
    train_steps: u64,
    test_steps: u64,
    ddpg: DdpgConfig,
    env: sim_core::EnvConfig,
}

/// The key of `spec` under result version `version`.
pub fn run_key(spec: &JobSpec, version: u32) -> RunKey {
    let mut env = spec.env_config();
    // `+ 0.0`: -0 and 0 are one weight, as the grid's duplicate check has it.
    env.reward.w_j += 0.0;
    let content = Content {
        version,
        seed: spec.seed,
        train_steps: spec.train_steps,
        test_steps: spec.test_steps,
        ddpg: spec.ddpg.effective(),
        env,
    };
    // Plain structs of numbers and strings: serialising cannot fail.
    let bytes = serde_json::to_vec(&content).expect("a run's content serialises");
    RunKey(hex(&Sha256::digest(&bytes)[..8]))
}
