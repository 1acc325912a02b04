//! The matrix kernel's throughput at the shapes of SAC's 256x256 networks on a batch of 256 (single-threaded, as
//! the host engines call it): `cargo run --release -p bsp-nn --example gemm_probe`.
use bsp_nn::host::kernels::matmul;

fn main() {
    for &(m, n, k) in &[
        (256usize, 256usize, 256usize),
        (256, 256, 30),
        (256, 12, 256),
    ] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        for (name, ast, bst) in [
            ("a b", (k, 1), (n, 1)),
            ("a^T b", (1, m), (n, 1)),
            ("a b^T", (k, 1), (1, k)),
        ] {
            let reps = 400;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                matmul(m, n, k, &mut c, false, &a, ast, &b, bst);
            }
            let s = t.elapsed().as_secs_f64() / reps as f64;
            let flop = 2.0 * (m * n * k) as f64;
            println!(
                "[{m} x {k}] x [{k} x {n}] ({name}): {:.1} us, {:.1} GFLOP/s",
                s * 1e6,
                flop / s / 1e9
            );
        }
    }
}
