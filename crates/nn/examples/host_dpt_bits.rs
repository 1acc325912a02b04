//! Prints a checksum of the DPT host engine's loss and gradient bits for a fixed model and batch, so runs on CPUs of
//! different vector widths can be compared (issue 14): `cargo run --release -p bsp-nn --example host_dpt_bits`,
//! and the same binary under `qemu-x86_64 -cpu Haswell-v4` (AVX2, no AVX-512) and `-cpu Nehalem` (SSE only).
use bsp_nn::DptConfig;
use bsp_nn::host::dpt::{HostDpt, LossWeights, Windows, Workspace};

fn main() {
    let cfg = DptConfig::new(24, 6);
    let mut host = HostDpt::new(&cfg).expect("default config");
    let mut rng = bsp_core::RandomState::new(11);
    host.params
        .iter_mut()
        .for_each(|p| *p = rng.uniform(-0.2, 0.2) as f32);
    let (b, l) = (16, 32);
    let valid: Vec<usize> = (0..b).map(|i| 1 + (i * 7) % l).collect();
    let mut draw =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect() };
    let (states, actions, next) = (draw(b * l * 24), draw(b * l * 6), draw(b * 24));
    let mut r = bsp_core::RandomState::new(3);
    let mask = bsp_nn::sample_token_mask(&valid, l, 0.3, || r.random_sample());
    let win = Windows {
        len: l,
        states: &states,
        actions: &actions,
        valid: &valid,
        mask: Some(&mask),
    };
    let w = LossWeights {
        state: 1.0,
        action: 1.0,
        next_state: 10.0 / 24.0,
        // The batch the checksums in docs/dpt.md were taken on (issue 14): the query on the masked windows.
        query_masked: true,
    };
    for threads in [1, 2] {
        let mut ws = Workspace::new(threads);
        let parts = host.training_grads(&mut ws, &win, &next, w);
        // FNV-1a over the gradient's bits.
        let hash = ws.grad.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, g| {
            (h ^ g.to_bits() as u64).wrapping_mul(0x0100_0000_01b3)
        });
        println!(
            "{threads} thread(s): simd lanes {}, recon {:.9} next {:.9}, gradient bits {hash:016x}",
            bsp_nn::host::kernels::simd_lanes(),
            parts.recon,
            parts.next_state
        );
    }
}
