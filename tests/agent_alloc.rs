//! The step API allocates nothing per step after the first (which copies the weights into the
//! host acting engine): a counting global allocator around `Agent::step`, for the actor on
//! states. Its own test binary, since the allocator counts the whole process. (On pixels the
//! `gemm` crate's packing buffers of the encoder's convolutions are still allocated per call:
//! two per layer; see ARCHITECTURE.md §4, the step API.)

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use reverie::{Agent, AgentOptions, Observation};
use reverie_tests::{build_dir, train_tiny};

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

#[test]
fn actor_steps_allocate_nothing_after_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let file = train_tiny(&dir.path().join("run"), "tiny");
    let opts = AgentOptions {
        planner: Some("actor".into()),
        plugin_path: vec![build_dir()],
        ..Default::default()
    };
    let mut agent = Agent::open(&file, opts).unwrap();
    let reverie::model::ObsSpace::State { dim } = agent.spec().obs else {
        panic!("the tiny preset observes states");
    };
    let state = vec![0.1f32; dim];
    let obs = Observation::State(&state);
    agent.step(obs).unwrap();
    ALLOCATIONS.store(0, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    let mut sum = 0.0;
    for t in 0..200 {
        if t == 100 {
            agent.reset().unwrap();
        }
        sum += agent.step(obs).unwrap()[0];
    }
    COUNTING.store(false, Ordering::Relaxed);
    assert!(sum.is_finite());
    assert_eq!(
        ALLOCATIONS.load(Ordering::Relaxed),
        0,
        "heap allocations in 200 steps"
    );
}
