//! Worker benchmarks, single-threaded (`RAYON_NUM_THREADS=1` is forced):
//! - training throughput: env steps per second with one update per step,
//!   and, in steady state (training steps 20k to 30k), the allocations
//!   (counted by this binary's global allocator, which defers to the one
//!   the product ships, `worker::alloc`) and minor page faults
//!   (`getrusage`) per 10,000 steps;
//! - the cost of one DDPG update alone, and its split into the matrix
//!   products (`worker::gemm`, timed from inside) and everything else, on
//!   `gemm`'s kernel and on the AVX-512 one, alternated; training
//!   throughput on both too;
//! - one job's training throughput with its products on 1, 2 and 4
//!   threads (its own pool, whatever `RAYON_NUM_THREADS` says);
//! - test throughput: deterministic batch-1 policy plus env;
//! - checkpoint write time and size with a full 1.5M-transition replay;
//! - TD3 against DDPG, alternated: one update, and whole training steps.
//!
//! Run: `cargo bench -p worker` (add `-- --skip-checkpoint` to skip the
//! checkpoint, `-- --update-only` to time only the update, on the kernel
//! that ships, for a profiler, `-- --td3-only` for TD3 against DDPG alone).

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use sim_core::{EnvConfig, MergeEnv, STATE_DIM};
use worker::agent::Ddpg;
use worker::replay::Transition;
use worker::update::Workspace;
use worker::{run_job, DdpgConfig, JobSpec, Threads};

/// The product's allocator, with every allocation counted.
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: defers to the product's allocator; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { worker::alloc::ALLOCATOR.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { worker::alloc::ALLOCATOR.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { worker::alloc::ALLOCATOR.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { worker::alloc::ALLOCATOR.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Minor page faults of this process so far.
fn minor_faults() -> u64 {
    // SAFETY: getrusage writes into the struct we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: as above; RUSAGE_SELF is always valid.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    u.ru_minflt as u64
}

fn main() {
    worker::alloc::keep_memory();
    // SAFETY: set before any thread exists; rayon reads it when its pool starts.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    let args: Vec<String> = std::env::args().collect();
    let full = args.iter().any(|a| a == "--bench");
    if args.iter().any(|a| a == "--td3-only") {
        td3_against_ddpg(full);
        return;
    }

    // One update, in isolation, on a replay of random-looking transitions.
    let env_cfg = EnvConfig::default();
    let mut agent = Ddpg::new(DdpgConfig::default(), &env_cfg, 1);
    for k in 0..10_000 {
        let x = (k as f32 * 0.013).sin();
        let s = std::array::from_fn(|i| x * (i as f32 + 1.0) * 0.1);
        agent.replay.push(&Transition {
            s,
            u: x,
            r: -0.01 * x,
            terminated: f32::from(u8::from(k % 80 == 0)),
            s_next: s,
        });
    }
    let n = if full { 5000 } else { 50 };
    let mut ws = Workspace::new(&agent);
    for _ in 0..n / 10 {
        agent.update(&mut ws).expect("update");
    }
    // Each kernel in turn, alternated, so that both see this machine as it
    // is: `gemm`'s AVX2 kernel alone, then with the AVX-512 one (the same
    // bits, `worker::gemm::avx512`) where this CPU has it.
    let kernels: &[(bool, &str)] = &[(false, "gemm's kernel"), (true, "with the AVX-512 kernel")];
    worker::gemm::wide_kernel(true);
    let wide = worker::gemm::wide_kernel_runs();
    // For a profiler (`--update-only`), only the kernel that ships.
    let update_only = args.iter().any(|a| a == "--update-only");
    for _ in 0..2 {
        for &(on, label) in kernels.iter().filter(|(on, _)| if update_only { *on == wide } else { !on || wide }) {
            worker::gemm::wide_kernel(on);
            time_update(&mut agent, &mut ws, n, label);
        }
    }
    worker::gemm::wide_kernel(true);
    if !wide {
        println!("  (this CPU has no AVX-512: every product runs on gemm's kernel)");
    }
    if update_only {
        return; // for profiling the update alone
    }

    // Whole training steps through the job runner, test phase excluded.
    let steps = if full { 40_000 } else { 500 };
    let spec = JobSpec { train_steps: steps, test_steps: 1, checkpoint_every: steps, ..JobSpec::study(0.0, 1) };
    // (allocations, faults) at training steps 20k and 30k.
    let mut marks = Vec::new();
    let t = Instant::now();
    run_job(&spec, None, false, &mut |p| {
        if let worker::Progress::Train { step: 20_000 | 30_000, .. } = p {
            marks.push((ALLOCATIONS.load(Ordering::Relaxed), minor_faults()));
        }
    })
    .expect("job");
    let secs = t.elapsed().as_secs_f64();
    println!("training: {steps} steps in {secs:.2} s = {:.0} steps/s (one update per step)", steps as f64 / secs);
    if wide {
        worker::gemm::wide_kernel(false);
        let t = Instant::now();
        run_job(&spec, None, false, &mut |_| {}).expect("job");
        let secs = t.elapsed().as_secs_f64();
        println!("training on gemm's kernel alone: {steps} steps in {secs:.2} s = {:.0} steps/s", steps as f64 / secs);
        worker::gemm::wide_kernel(true);
    }
    if let [(a0, f0), (a1, f1)] = marks[..] {
        println!(
            "training, steady state (steps 20k-30k): {} allocations and {} minor page faults per 10k steps \
             (target: under 100 faults)",
            a1 - a0,
            f1 - f0
        );
    }

    // One job's training at 1, 2 and 4 threads for its products (stage 3):
    // the same bits, and the speed this machine's cores allow.
    let steps = if full { 20_000 } else { 500 };
    let spec = JobSpec { train_steps: steps, test_steps: 1, checkpoint_every: steps, ..JobSpec::study(0.0, 1) };
    let mut first = None;
    for n in [1, 2, 4] {
        let t = Instant::now();
        let out = worker::run_job_with(&spec, None, false, &mut |_| {}, &Default::default(), &Threads::fixed(n))
            .expect("job");
        let secs = t.elapsed().as_secs_f64();
        let same = first.get_or_insert_with(|| out.records.clone()) == &out.records;
        println!(
            "training on {n} thread(s): {steps} steps in {secs:.2} s = {:.0} steps/s, records {} the 1-thread ones",
            steps as f64 / secs,
            if same { "bit-identical to" } else { "DIFFERENT from" }
        );
    }

    // Deterministic policy plus env, as in the test phase.
    let steps = if full { 2_000_000 } else { 10_000 };
    let mut env = MergeEnv::new(env_cfg.clone(), 2).expect("valid");
    let mut obs = env.reset();
    let t = Instant::now();
    for _ in 0..steps {
        let u = agent.policy(&obs.normalized(&env_cfg));
        let r = env.step(agent.accel(u));
        obs = if r.outcome.is_some() { env.reset() } else { r.obs };
    }
    let secs = t.elapsed().as_secs_f64();
    println!("test: {steps} steps in {secs:.2} s = {:.0} steps/s (batch-1 policy + env)", steps as f64 / secs);

    if full && !args.iter().any(|a| a == "--skip-checkpoint") {
        checkpoint_bench();
    }
    td3_against_ddpg(full);
}

/// An agent of `algorithm` with the study's settings on a replay of
/// 10,000 random-looking transitions.
fn filled_agent(algorithm: worker::Algorithm) -> Ddpg {
    let cfg = DdpgConfig { algorithm, ..DdpgConfig::default() };
    let mut agent = Ddpg::new(cfg, &EnvConfig::default(), 1);
    for k in 0..10_000 {
        let x = (k as f32 * 0.013).sin();
        let s = std::array::from_fn(|i| x * (i as f32 + 1.0) * 0.1);
        let terminated = f32::from(u8::from(k % 80 == 0));
        agent.replay.push(&Transition { s, u: x, r: -0.01 * x, terminated, s_next: s });
    }
    agent
}

/// TD3's update and training step against DDPG's, alternated over three
/// rounds so that both see the machine alike (goal: TD3 at most 1.6x).
fn td3_against_ddpg(full: bool) {
    use worker::Algorithm::{Ddpg as D, Td3 as T};
    let (n, steps) = if full { (5000, 20_000) } else { (50, 500) };
    let mut agents = [filled_agent(D), filled_agent(T)];
    let mut wss: Vec<Workspace> = agents.iter().map(Workspace::new).collect();
    for (a, ws) in agents.iter_mut().zip(&mut wss) {
        for _ in 0..n / 10 {
            a.update(ws).expect("update");
        }
    }
    let mut times = [[0.0f64; 2]; 2]; // [update us, training steps/s] per algorithm, summed
    for round in 1..=3 {
        for (k, algorithm) in [D, T].into_iter().enumerate() {
            let t = Instant::now();
            for _ in 0..n {
                agents[k].update(&mut wss[k]).expect("update");
            }
            let update_us = t.elapsed().as_secs_f64() * 1e6 / n as f64;
            let mut spec =
                JobSpec { train_steps: steps, test_steps: 1, checkpoint_every: steps, ..JobSpec::study(0.0, 1) };
            spec.ddpg.algorithm = algorithm;
            let t = Instant::now();
            run_job(&spec, None, false, &mut |_| {}).expect("job");
            let rate = steps as f64 / t.elapsed().as_secs_f64();
            println!("round {round}, {algorithm}: update {update_us:.1} us, training {rate:.0} steps/s");
            times[k][0] += update_us;
            times[k][1] += rate;
        }
    }
    println!(
        "td3 / ddpg: update {:.2}x, training step {:.2}x (goal: at most 1.6x)",
        times[1][0] / times[0][0],
        times[0][1] / times[1][1]
    );
}

/// Times `n` updates, then `n` more with the products timed from inside
/// (two clock reads a product, some 25 products an update).
fn time_update(agent: &mut Ddpg, ws: &mut Workspace, n: usize, label: &str) {
    let t = Instant::now();
    for _ in 0..n {
        agent.update(ws).expect("update");
    }
    let update_us = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    println!("ddpg update (batch 128, 64x64 nets), {label}: {update_us:.1} us");
    worker::gemm::profile(true);
    let t = Instant::now();
    for _ in 0..n {
        agent.update(ws).expect("update");
    }
    let total = t.elapsed().as_secs_f64() * 1e6 / n as f64;
    let (spent, flops) = worker::gemm::profiled();
    worker::gemm::profile(false);
    let gemm_us = spent.as_secs_f64() * 1e6 / n as f64;
    println!(
        "  split: matrix products {gemm_us:.1} us ({:.1} MFLOP at {:.1} GFLOP/s), the rest {:.1} us = {:.1}% of the update \
         (target: under 15%)",
        flops as f64 / n as f64 / 1e6,
        flops as f64 / spent.as_secs_f64() / 1e9,
        total - gemm_us,
        100.0 * (total - gemm_us) / total
    );
}

/// A 1.5M-transition replay checkpointed twice: the first checkpoint
/// writes it all, the next one only the 100k transitions added since.
fn checkpoint_bench() {
    use worker::checkpoint::{self, State};
    let dir = std::env::temp_dir().join(format!("worker-ckpt-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = JobSpec::study(0.0, 1);
    let mut agent = Ddpg::new(spec.ddpg.clone(), &spec.env_config(), 1);
    let push = |agent: &mut Ddpg, n: u64| {
        for k in 0..n {
            let x = (k as f32 * 0.013).sin();
            let s = [x; STATE_DIM];
            agent.replay.push(&Transition { s, u: x, r: x, terminated: 0.0, s_next: s });
        }
    };
    let mut env = MergeEnv::new(spec.env_config(), 1).expect("valid");
    let obs = Some(env.reset());
    let mut state = State { obs, ..State::fresh(&spec, agent.rng.clone(), env) };
    for (label, n) in [("full, 1.5M transitions", 1_500_000u64), ("incremental, +100k", 100_000)] {
        push(&mut agent, n);
        let since = state.replay_pushed;
        state.step += n;
        state.replay_pushed = agent.replay.pushed();
        let before = size(&dir);
        let t = Instant::now();
        checkpoint::save(&dir, &agent, &state, since).expect("checkpoint");
        let secs = t.elapsed().as_secs_f64();
        let mb = (size(&dir) - before) as f64 / 1e6;
        println!("checkpoint {label}: {secs:.3} s, {mb:.1} MB written");
    }
    let t = Instant::now();
    let (restored, _) = checkpoint::load(&dir).expect("load");
    println!("checkpoint load (1.6M transitions): {:.3} s", t.elapsed().as_secs_f64());
    assert_eq!(restored.replay, agent.replay);
    let _ = std::fs::remove_dir_all(&dir);
}

fn size(dir: &std::path::Path) -> u64 {
    walk(dir).iter().map(|p| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)).sum()
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}
