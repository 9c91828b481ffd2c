//! `plan` allocates nothing after creation: every buffer lives in the instance. Counted with a
//! global allocator around the core's `plan` (the SDK's vtable shim adds one `A`-float buffer of
//! its own per call, outside the plugin's control).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use reverie_planner_common::{Cem, CemConfig, PlanModel};
use reverie_sdk::{PlannerSpec, PluginResult};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

struct Bowl;

impl PlanModel for Bowl {
    fn action_dim(&self) -> usize {
        2
    }
    fn evaluate(
        &mut self,
        actions: &[f32],
        _n: usize,
        h: usize,
        returns: &mut [f32],
    ) -> PluginResult<()> {
        for (r, s) in returns.iter_mut().zip(actions.chunks_exact(2 * h)) {
            *r = -s.iter().map(|x| (x - 0.3) * (x - 0.3)).sum::<f32>();
        }
        Ok(())
    }
    fn policy_rollout(
        &mut self,
        _n: usize,
        _h: usize,
        _s: bool,
        actions: &mut [f32],
    ) -> PluginResult<()> {
        actions.fill(0.1);
        Ok(())
    }
}

#[test]
fn plan_allocates_nothing_after_creation() {
    let spec = PlannerSpec {
        action_dim: 2,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        seed: 4,
    };
    let mut cem = Cem::new("dyna-mpc", CemConfig::DYNA_MPC, &spec).unwrap();
    let mut action = [0f32; 2];
    let mut model = Bowl;
    cem.plan(&mut model, true, &mut action).unwrap();
    let before = ALLOCS.load(Ordering::Relaxed);
    for explore in [true, false, true] {
        cem.plan(&mut model, explore, &mut action).unwrap();
    }
    cem.reset();
    cem.plan(&mut model, true, &mut action).unwrap();
    assert_eq!(ALLOCS.load(Ordering::Relaxed) - before, 0);
}
