//! A planner's model calls (`ImagineNet::evaluate`, `policy_rollout`) allocate nothing once
//! their buffers have grown, on one thread and with their products split over a pool of two
//! (inside the pool, rayon's joins use the workers' own queues): a counting global allocator
//! over the whole process, so this binary holds one test.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use candle_core::Device;
use reverie_nn::kernels::act::ActorNet;
use reverie_nn::kernels::imagine::{ImagineNet, Score};
use reverie_nn::kernels::plan::{MlpNet, PriorNet};
use reverie_nn::{Linear, LnGru, Mlp, ParamStore, Rng, Vb};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: defers to the system allocator; counting has no effect on the memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn model_calls_do_not_allocate_once_grown() {
    // The cpu preset's shapes and Dyna-MPC's candidate count, so that the products are as
    // large as a planner's (the `gemm` crate packs, and allocates, above a few rows).
    let dev = Device::Cpu;
    let mut rng = Rng::new(5);
    let mut store = ParamStore::new();
    let (g, cl, d, hid, a, units, n, h) = (16, 16, 128, 128, 6, 256, 537, 5);
    let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
    let img_in = Linear::new(&mut vb.pp("i"), g * cl + a, hid, true).unwrap();
    let cell = LnGru::new(&mut vb.pp("gru"), hid, d, 1e-5).unwrap();
    let img_out = Linear::new(&mut vb.pp("o"), d, hid, true).unwrap();
    let img_dist = Linear::new(&mut vb.pp("d"), hid, g * cl, true).unwrap();
    let head = Mlp::new(&mut vb.pp("r"), g * cl + d, units, 2, Some(1)).unwrap();
    let actor = Mlp::new(&mut vb.pp("a"), g * cl + d, units, 2, None).unwrap();
    let mean = Linear::new(&mut vb.pp("am"), units, a, true).unwrap();
    let std = Linear::new(&mut vb.pp("as"), units, a, true).unwrap();
    let prior = PriorNet::new(&img_in, &cell, &img_out, &img_dist, g, cl).unwrap();
    let actor = ActorNet::new(&actor, &mean, &std, 0.1).unwrap();
    let (reward, critic) = (MlpNet::new(&head).unwrap(), MlpNet::new(&head).unwrap());
    let mut net = ImagineNet::new(prior, reward, critic, actor);
    let deter = vec![0.1f32; d];
    let idx: Vec<u32> = (0..g as u32).collect();
    let actions = rng.uniform_vec(n * h * a, -1.0, 1.0);
    let (mut returns, mut rolled) = (vec![0.0f32; n], vec![0.0f32; 25 * h * a]);
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut call = |rng: &mut Rng, net: &mut ImagineNet| {
                net.policy_rollout((&deter, &idx), 25, h, true, rng, &mut rolled)
                    .unwrap();
                for value in [true, false] {
                    let score = Score {
                        gamma: 0.99,
                        lambda: 0.95,
                        value,
                    };
                    net.evaluate((&deter, &idx), &actions, n, h, score, rng, &mut returns)
                        .unwrap();
                }
            };
            call(&mut rng, &mut net);
            ALLOCS.store(0, Ordering::Relaxed);
            COUNTING.store(true, Ordering::Relaxed);
            for _ in 0..3 {
                call(&mut rng, &mut net);
            }
            COUNTING.store(false, Ordering::Relaxed);
            let n = ALLOCS.load(Ordering::Relaxed);
            assert_eq!(
                n, 0,
                "allocations in 3 rounds of model calls on {threads} threads"
            );
        });
    }
    assert!(returns.iter().all(|v| v.is_finite()));
    assert!(rolled.iter().all(|v| v.abs() < 1.0));
}
