//! The acting engine allocates nothing inside a step (nor when it copies new weights), on
//! pixels (its convolutions' products run on `sgemm_unpacked`, not the `gemm` crate, which
//! allocates its packing buffers per call) and on states: a counting global allocator,
//! counted on the test's own thread only.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use candle_core::{Device, Tensor};
use reverie_nn::kernels::act::{ActLayers, ActNet, EncoderLayers};
use reverie_nn::{Conv2d, Linear, LnGru, Mlp, ParamStore, Rng, Vb};

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: defers to the system allocator; the counter is a const-initialised thread local
// without a destructor, so touching it never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        System.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

#[test]
fn act_steps_and_weight_copies_do_not_allocate() {
    let dev = Device::Cpu;
    let mut rng = Rng::new(3);
    let mut store = ParamStore::new();
    let (g, cl, d, hid, a, units) = (4, 5, 16, 12, 3, 20);
    let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
    // A 3×64×64 image through two convs (→ 8×14×14), and a 7-dim state through an MLP.
    let convs = vec![
        Conv2d::new(&mut vb.pp("c0"), 3, 4, 4, 2).unwrap(),
        Conv2d::new(&mut vb.pp("c1"), 4, 8, 4, 2).unwrap(),
    ];
    let cnn_embed = 8 * 14 * 14;
    let enc_mlp = Mlp::new(&mut vb.pp("e"), 7, 10, 2, None).unwrap();
    let img_in = Linear::new(&mut vb.pp("i"), g * cl + a, hid, true).unwrap();
    let cell = LnGru::new(&mut vb.pp("gru"), hid, d, 1e-5).unwrap();
    let obs_out_cnn = Linear::new(&mut vb.pp("oc"), d + cnn_embed, hid, true).unwrap();
    let obs_out_mlp = Linear::new(&mut vb.pp("om"), d + 10, hid, true).unwrap();
    let obs_dist = Linear::new(&mut vb.pp("od"), hid, g * cl, true).unwrap();
    let actor = Mlp::new(&mut vb.pp("a"), g * cl + d, units, 2, None).unwrap();
    let mean = Linear::new(&mut vb.pp("am"), units, a, true).unwrap();
    let std = Linear::new(&mut vb.pp("as"), units, a, true).unwrap();
    let cases = [
        (
            EncoderLayers::Cnn {
                convs: &convs,
                input: [3, 64, 64],
            },
            &obs_out_cnn,
            3 * 64 * 64,
        ),
        (EncoderLayers::Mlp(&enc_mlp), &obs_out_mlp, 7),
    ];
    for (encoder, obs_out, obs_len) in cases {
        let layers = ActLayers {
            encoder,
            img_in: &img_in,
            cell: &cell,
            obs_out,
            obs_dist: &obs_dist,
            groups: g,
            classes: cl,
            actor: &actor,
            actor_mean: &mean,
            actor_std: &std,
            min_std: 0.1,
        };
        let mut net = ActNet::new(&layers).unwrap();
        let mut s = net.initial();
        let obs: Vec<f32> = Tensor::randn(0f32, 1.0, obs_len, &dev)
            .unwrap()
            .to_vec1()
            .unwrap();
        // One warm-up step (CPU feature detection).
        net.step(&obs, true, true, &mut rng, &mut s);
        let before = allocs();
        for i in 0..10 {
            net.step(&obs, i == 4, i % 2 == 0, &mut rng, &mut s);
        }
        assert_eq!(allocs() - before, 0, "allocations in 10 steps");
        net.copy_weights(&layers).unwrap();
        assert_eq!(allocs() - before, 0, "allocations in a weight copy");
        assert!(s.action.iter().all(|v| v.abs() < 1.0));
    }
}
