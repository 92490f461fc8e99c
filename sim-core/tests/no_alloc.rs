//! Steady-state stepping allocates nothing: vehicle storage is reused.
//!
//! A counting global allocator wraps the system one; after a warm-up that
//! fills the road, 200,000 control steps with resets (and their traffic
//! buffers) must not allocate once. This binary holds this single test so
//! that no other test's allocations are counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use sim_core::{EnvConfig, MergeEnv};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: defers to the system allocator; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_and_resetting_do_not_allocate() {
    let mut env = MergeEnv::new(EnvConfig::default(), 4).expect("default config is valid");
    let mut obs = env.reset();
    let mut run = |steps: u32, env: &mut MergeEnv| {
        let mut episodes = 0;
        for _ in 0..steps {
            let r = env.step(0.4 * ((obs.p1.v + obs.f1.v) / 2.0 - obs.m.v));
            obs = r.obs;
            if r.outcome.is_some() {
                episodes += 1;
                obs = env.reset();
            }
        }
        episodes
    };
    run(10_000, &mut env);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let episodes = run(200_000, &mut env);
    let allocated = ALLOCATIONS.load(Ordering::Relaxed) - before;
    assert!(episodes > 1000, "{episodes} episodes");
    assert_eq!(allocated, 0, "{allocated} allocations in steady state");
}
