//! The step API allocates nothing per step after the first (which copies the weights into the
//! host engines and grows the model calls' buffers): a counting global allocator around
//! `Agent::step`, for the actor on states and on pixels (whose convolutions run on
//! `sgemm_unpacked`, which packs into the stack), and for the Dyna-MPC and MPPI plugins, whose
//! model calls run on `kernels::imagine`; and for a fine-tuned skill agent. It counts the host's allocations (a Rust plugin
//! library has its own allocator; the planners' CEM core allocates only at creation and in
//! `save`). Its own test binary, since the allocator counts the whole process.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use reverie::{Agent, AgentOptions, Observation};
use reverie_tests::{build_dir, skill_agent, train_tiny};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; counting has no effect on the memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// `steps` steps (a reset halfway) of an agent on `file` with `planner` and `threads` (0: the
/// caller's thread and rayon's global pool) after its first, counted.
fn allocations_in_steps(
    file: &std::path::Path,
    planner: &str,
    steps: usize,
    threads: usize,
) -> usize {
    let opts = AgentOptions {
        planner: Some(planner.into()),
        threads,
        plugin_path: vec![build_dir()],
        ..Default::default()
    };
    let mut agent = Agent::open(file, opts).unwrap();
    let (state, frame);
    let obs = match agent.spec().obs {
        reverie::model::ObsSpace::State { dim } => {
            state = vec![0.1f32; dim];
            Observation::State(&state)
        }
        reverie::model::ObsSpace::Pixels {
            height,
            width,
            channels,
        } => {
            frame = (0..height * width * channels)
                .map(|i| (i * 7 % 251) as u8)
                .collect::<Vec<u8>>();
            Observation::Pixels(&frame)
        }
    };
    agent.step(obs).unwrap();
    ALLOCATIONS.store(0, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    let mut sum = 0.0;
    for t in 0..steps {
        if t == steps / 2 {
            agent.reset().unwrap();
        }
        sum += agent.step(obs).unwrap()[0];
    }
    COUNTING.store(false, Ordering::Relaxed);
    assert!(sum.is_finite());
    ALLOCATIONS.load(Ordering::Relaxed)
}

// One test: the allocator counts the whole process, so nothing may run beside it.
#[test]
fn steps_allocate_nothing_after_the_first() {
    // One thread in rayon's global pool: the kernels then never hand work to a pool.
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    // A fine-tuned skill agent too (its skill folded into the host engines' weights), with the
    // actor and Dyna-MPC, the planner it is fine-tuned with.
    let skill = skill_agent(&dir.path().join("skill")).1;
    let all: &[(&str, usize)] = &[("actor", 200), ("dyna_mpc", 20), ("mppi", 6)];
    for (name, file, planners) in [
        ("tiny", train_tiny(&dir.path().join("tiny"), "tiny"), all),
        (
            "tiny-pixels",
            train_tiny(&dir.path().join("tiny-pixels"), "tiny-pixels"),
            all,
        ),
        ("a DIAYN agent", skill, &all[..2]),
    ] {
        for &(planner, steps) in planners {
            assert_eq!(
                allocations_in_steps(&file, planner, steps, 0),
                0,
                "heap allocations in {steps} steps with {planner} at {name}"
            );
        }
    }
    // On a pool of two threads each step enters the pool once (`ThreadPool::install`), and
    // rayon's injection queue allocates a block per 63 entries (products split inside the pool
    // allocate nothing: runtime/nn/tests/imagine_alloc.rs). Counted: 2 in 64 steps on a quiet
    // machine, 3 beside the pixel smoke test and two training runs (an allocation inside rayon
    // under load, not traced); products that allocate per call (the `gemm` crate's packing)
    // would count hundreds per step.
    let file = dir.path().join("tiny/ckpt");
    let latest = std::fs::read_to_string(file.join("LATEST")).unwrap();
    let file = file.join(latest.trim()).join("agent.safetensors");
    let steps = 64;
    let n = allocations_in_steps(&file, "dyna_mpc", steps, 2);
    assert!(
        n <= steps / 8,
        "{n} allocations in {steps} steps on 2 threads"
    );
}
