//! The replay memory: a ring buffer of transitions in flat `f32` columns.
//!
//! Columns rather than a `Vec` of structs, because a mini-batch is then one
//! gather per column, into buffers the caller keeps. Pushes only ever
//! append or overwrite the oldest row, so the rows added since any earlier
//! moment are a contiguous run of push indices: that is what makes
//! checkpoints incremental.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use sim_core::STATE_DIM;

/// One transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// Normalised state.
    pub s: [f32; STATE_DIM],
    /// Action in the actor's [-1, 1] space.
    pub u: f32,
    /// Reward.
    pub r: f32,
    /// 1 if the transition ended the episode for the critic (not a timeout).
    pub terminated: f32,
    /// Normalised next state.
    pub s_next: [f32; STATE_DIM],
}

/// A sampled mini-batch's scalars (its states go where the caller puts
/// them, see [`Replay::sample_into`]); reused from one sample to the next,
/// so that sampling allocates nothing once the buffers have grown.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    /// `B`.
    pub u: Vec<f32>,
    /// `B`.
    pub r: Vec<f32>,
    /// `gamma * (1 - terminated)`, `B`.
    pub discount: Vec<f32>,
    /// The rows drawn, in draw order.
    rows: Vec<usize>,
}

/// The ring buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    capacity: usize,
    /// Transitions ever pushed; the next row written is `pushed % capacity`.
    pushed: u64,
    s: Vec<f32>,
    u: Vec<f32>,
    r: Vec<f32>,
    terminated: Vec<f32>,
    s_next: Vec<f32>,
}

/// Columns of a run of consecutive pushes, for checkpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayChunk {
    /// Push index of the first row.
    pub start: u64,
    /// States, `len × STATE_DIM`.
    pub s: Vec<f32>,
    /// Actions.
    pub u: Vec<f32>,
    /// Rewards.
    pub r: Vec<f32>,
    /// Terminal flags.
    pub terminated: Vec<f32>,
    /// Next states, `len × STATE_DIM`.
    pub s_next: Vec<f32>,
}

impl ReplayChunk {
    /// The next states a checkpoint must store: a transition's next state
    /// is the following transition's state (bit for bit) except where an
    /// episode ended, and at the chunk's last row. Returns the row numbers
    /// whose next state is stored and those next states, in row order;
    /// [`ReplayChunk::dense_next`] rebuilds the rest.
    pub fn sparse_next(&self) -> (Vec<u32>, Vec<f32>) {
        let n = self.u.len();
        let (mut rows, mut explicit) = (Vec::new(), Vec::new());
        for k in 0..n {
            let next = &self.s_next[k * STATE_DIM..(k + 1) * STATE_DIM];
            let implied = k + 1 < n
                && next
                    .iter()
                    .zip(&self.s[(k + 1) * STATE_DIM..(k + 2) * STATE_DIM])
                    .all(|(a, b)| a.to_bits() == b.to_bits());
            if !implied {
                rows.push(k as u32);
                explicit.extend_from_slice(next);
            }
        }
        (rows, explicit)
    }

    /// The next states of every row, from the states `s` (`n × STATE_DIM`)
    /// and the stored ones ([`ReplayChunk::sparse_next`]); `None` when they
    /// do not fit together (rows out of order or range, sizes wrong, the
    /// last row not stored).
    pub fn dense_next(s: &[f32], rows: &[u32], explicit: &[f32]) -> Option<Vec<f32>> {
        let n = s.len() / STATE_DIM;
        if s.len() != n * STATE_DIM || explicit.len() != rows.len() * STATE_DIM {
            return None;
        }
        if n > 0 && rows.last() != Some(&(n as u32 - 1)) {
            return None;
        }
        let mut out = Vec::with_capacity(s.len());
        let mut stored = rows.iter().zip(explicit.chunks_exact(STATE_DIM)).peekable();
        for k in 0..n {
            match stored.peek() {
                Some((&row, next)) if row as usize == k => {
                    out.extend_from_slice(next);
                    stored.next();
                }
                Some((&row, _)) if (row as usize) < k => return None,
                _ => out.extend_from_slice(&s[(k + 1) * STATE_DIM..(k + 2) * STATE_DIM]),
            }
        }
        stored.next().is_none().then_some(out)
    }
}

impl Replay {
    /// An empty memory, with room for `capacity` transitions reserved (as
    /// address space: the pages are touched only as transitions arrive), so
    /// that growing never copies the columns into new memory.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            pushed: 0,
            s: Vec::with_capacity(capacity * STATE_DIM),
            u: Vec::with_capacity(capacity),
            r: Vec::with_capacity(capacity),
            terminated: Vec::with_capacity(capacity),
            s_next: Vec::with_capacity(capacity * STATE_DIM),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        (self.pushed as usize).min(self.capacity)
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.pushed == 0
    }

    /// Transitions ever pushed.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Adds a transition, overwriting the oldest one when full.
    pub fn push(&mut self, t: &Transition) {
        let row = (self.pushed % self.capacity as u64) as usize;
        if row == self.u.len() {
            self.s.extend_from_slice(&t.s);
            self.u.push(t.u);
            self.r.push(t.r);
            self.terminated.push(t.terminated);
            self.s_next.extend_from_slice(&t.s_next);
        } else {
            self.s[row * STATE_DIM..(row + 1) * STATE_DIM].copy_from_slice(&t.s);
            self.u[row] = t.u;
            self.r[row] = t.r;
            self.terminated[row] = t.terminated;
            self.s_next[row * STATE_DIM..(row + 1) * STATE_DIM].copy_from_slice(&t.s_next);
        }
        self.pushed += 1;
    }

    /// Samples `n` rows uniformly with replacement, one draw of `rng` per
    /// row: their scalars into `b`, and each row's state and next state
    /// handed to `states` with the row's place in the batch, so that they
    /// are copied once, straight to where the networks read them.
    ///
    /// The rows are drawn first and their memory prefetched a few rows
    /// ahead of the copy: in a replay of a million rows nearly every row is
    /// a cache miss, and so the misses overlap instead of coming one after
    /// another.
    pub fn sample_into(
        &self,
        n: usize,
        gamma: f32,
        rng: &mut ChaCha8Rng,
        b: &mut Batch,
        mut states: impl FnMut(usize, &[f32; STATE_DIM], &[f32; STATE_DIM]),
    ) {
        /// Rows prefetched ahead of the one copied (our choice).
        const AHEAD: usize = 8;
        let len = self.len();
        for col in [&mut b.u, &mut b.r, &mut b.discount] {
            col.clear();
        }
        b.rows.clear();
        b.rows.extend((0..n).map(|_| rng.random_range(0..len)));
        // Rows as arrays: a copy of known length is a few vector moves,
        // where a slice's is a call to memmove per row.
        let (s, s_next) = (self.s.as_chunks::<STATE_DIM>().0, self.s_next.as_chunks::<STATE_DIM>().0);
        for &i in b.rows.iter().take(AHEAD) {
            self.prefetch(i);
        }
        for (k, &i) in b.rows.iter().enumerate() {
            if let Some(&ahead) = b.rows.get(k + AHEAD) {
                self.prefetch(ahead);
            }
            states(k, &s[i], &s_next[i]);
            b.u.push(self.u[i]);
            b.r.push(self.r[i]);
            b.discount.push(gamma * (1.0 - self.terminated[i]));
        }
    }

    /// Asks the CPU to bring row `i` into its cache (a hint: nothing is
    /// read, no value changes).
    #[inline]
    fn prefetch(&self, i: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let states = [&self.s[i * STATE_DIM..], &self.s_next[i * STATE_DIM..]];
            // SAFETY: SSE is in every x86-64 CPU; a prefetch of an address
            // inside a slice reads nothing a program can see.
            unsafe {
                for state in states {
                    // A state spans up to two cache lines.
                    _mm_prefetch::<_MM_HINT_T0>(state.as_ptr().cast());
                    _mm_prefetch::<_MM_HINT_T0>(state[STATE_DIM - 1..].as_ptr().cast());
                }
                for col in [&self.u, &self.r, &self.terminated] {
                    _mm_prefetch::<_MM_HINT_T0>(col[i..].as_ptr().cast());
                }
            }
        }
    }

    /// The rows pushed at indices `from..pushed`. Those older than the
    /// capacity are gone, so `from` is raised to the oldest row held.
    pub fn chunk_since(&self, from: u64) -> ReplayChunk {
        let start = from.max(self.pushed.saturating_sub(self.capacity as u64));
        let mut c = ReplayChunk { start, s: vec![], u: vec![], r: vec![], terminated: vec![], s_next: vec![] };
        for k in start..self.pushed {
            let i = (k % self.capacity as u64) as usize;
            c.s.extend_from_slice(&self.s[i * STATE_DIM..(i + 1) * STATE_DIM]);
            c.s_next.extend_from_slice(&self.s_next[i * STATE_DIM..(i + 1) * STATE_DIM]);
            c.u.push(self.u[i]);
            c.r.push(self.r[i]);
            c.terminated.push(self.terminated[i]);
        }
        c
    }

    /// Replays a chunk's pushes. Chunks must arrive in push order with no
    /// hole; `false` (and no change) otherwise.
    pub fn apply(&mut self, c: &ReplayChunk) -> bool {
        let n = c.u.len();
        let shapes_ok =
            c.s.len() == n * STATE_DIM && c.s_next.len() == n * STATE_DIM && c.r.len() == n && c.terminated.len() == n;
        if !shapes_ok {
            return false;
        }
        if c.start > self.pushed {
            // Rows in between were never seen: fine only if the chunk alone
            // fills the whole ring (the checkpoint gap exceeded the capacity).
            if n < self.capacity {
                return false;
            }
            let cap = self.capacity;
            self.s.resize(cap * STATE_DIM, 0.0);
            self.s_next.resize(cap * STATE_DIM, 0.0);
            self.u.resize(cap, 0.0);
            self.r.resize(cap, 0.0);
            self.terminated.resize(cap, 0.0);
            self.pushed = c.start;
        }
        if c.start + n as u64 <= self.pushed {
            return true; // nothing new
        }
        let skip = (self.pushed - c.start) as usize;
        for k in skip..n {
            let mut t = Transition {
                s: [0.0; STATE_DIM],
                u: c.u[k],
                r: c.r[k],
                terminated: c.terminated[k],
                s_next: [0.0; STATE_DIM],
            };
            t.s.copy_from_slice(&c.s[k * STATE_DIM..(k + 1) * STATE_DIM]);
            t.s_next.copy_from_slice(&c.s_next[k * STATE_DIM..(k + 1) * STATE_DIM]);
            self.push(&t);
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn tr(k: usize) -> Transition {
        let x = k as f32;
        Transition { s: [x; STATE_DIM], u: x, r: -x, terminated: (k % 2) as f32, s_next: [x + 0.5; STATE_DIM] }
    }

    #[test]
    fn ring_overwrites_oldest_and_batches_have_column_shapes() {
        let mut rb = Replay::new(3);
        for k in 0..5 {
            rb.push(&tr(k));
        }
        assert_eq!((rb.len(), rb.pushed()), (3, 5));
        assert_eq!(rb.u, vec![3.0, 4.0, 2.0]);
        let mut b = Batch::default();
        let mut states = vec![];
        rb.sample_into(8, 0.99, &mut ChaCha8Rng::seed_from_u64(1), &mut b, |k, s, s_next| {
            states.push((k, s[0], s_next[0]))
        });
        assert_eq!((b.u.len(), b.discount.len(), states.len()), (8, 8, 8));
        for ((u, &d), &(k, s, s_next)) in b.u.iter().zip(&b.discount).zip(&states) {
            // Odd k terminated: discount 0; even k: gamma. Each row's
            // states are its own, in draw order.
            assert_eq!(d, if *u as usize % 2 == 1 { 0.0 } else { 0.99 });
            assert_eq!((s, s_next), (*u, *u + 0.5), "row {k}");
        }
        assert!(states.iter().enumerate().all(|(i, &(k, ..))| i == k));
    }

    #[test]
    fn next_states_are_stored_only_where_they_are_not_the_next_rows_state() {
        // Two episodes of 3 and 2 steps: next states chain within each.
        let state = |x: f32| [x; STATE_DIM];
        let mut r = Replay::new(10);
        for (s, next) in [(0.0, 1.0), (1.0, 2.0), (2.0, 9.0), (3.0, -0.0), (-0.0, 5.0)] {
            r.push(&Transition { s: state(s), u: 0.0, r: 0.0, terminated: 0.0, s_next: state(next) });
        }
        let c = r.chunk_since(0);
        let (rows, explicit) = c.sparse_next();
        // Row 2 ends the first episode; row 3's next state -0.0 is not the
        // bits of row 4's state... which is -0.0 too, so it is implied; row
        // 4 is the last.
        assert_eq!(rows, vec![2, 4]);
        assert_eq!(explicit.len(), 2 * STATE_DIM);
        let dense = ReplayChunk::dense_next(&c.s, &rows, &explicit).unwrap();
        assert!(dense.iter().zip(&c.s_next).all(|(a, b)| a.to_bits() == b.to_bits()), "bit for bit");
        // Positive zero is not negative zero: stored, not implied.
        let mut z = c.clone();
        z.s[4 * STATE_DIM..].fill(0.0);
        assert_eq!(z.sparse_next().0, vec![2, 3, 4]);
        assert_eq!(ReplayChunk::dense_next(&c.s, &[2], &explicit[..STATE_DIM]), None, "the last row must be stored");
        assert_eq!(ReplayChunk::dense_next(&c.s, &[4, 2], &explicit), None, "rows in order");
        assert_eq!(ReplayChunk::dense_next(&c.s, &[2, 4], &explicit[1..]), None);
    }

    #[test]
    fn chunks_rebuild_the_same_buffer() {
        let mut rb = Replay::new(4);
        let mut copy = Replay::new(4);
        let mut mark = 0;
        for k in 0..11 {
            rb.push(&tr(k));
            if k % 3 == 2 {
                assert!(copy.apply(&rb.chunk_since(mark)));
                mark = rb.pushed();
            }
        }
        assert!(copy.apply(&rb.chunk_since(mark)));
        assert_eq!(copy, rb);
        // A hole is refused.
        let mut fresh = Replay::new(4);
        assert!(!fresh.apply(&rb.chunk_since(9)));
    }
}
