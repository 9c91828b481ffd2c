//! The step API allocates nothing per step after the first (which copies the weights into the
//! host acting engine): a counting global allocator around `Agent::step`, for the actor on
//! states and on pixels (whose convolutions run on `sgemm_unpacked`, which packs into the
//! stack). Its own test binary, since the allocator counts the whole process.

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

/// 200 steps (a reset halfway) of an agent on `file` after its first, counted.
fn allocations_in_steps(file: &std::path::Path) -> usize {
    let opts = AgentOptions {
        planner: Some("actor".into()),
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
    for t in 0..200 {
        if t == 100 {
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
fn actor_steps_allocate_nothing_after_the_first() {
    let dir = tempfile::tempdir().unwrap();
    for preset in ["tiny", "tiny-pixels"] {
        let file = train_tiny(&dir.path().join(preset), preset);
        assert_eq!(
            allocations_in_steps(&file),
            0,
            "heap allocations in 200 steps at {preset}"
        );
    }
}
