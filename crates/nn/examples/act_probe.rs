//! Throughput of the TD-MPC2 element functions and LayerNorm on a planning-sized tensor (512 x 384).
use bsp_nn::host::act::{mish_forward, simnorm_forward};
use bsp_nn::host::layernorm::layernorm_forward;
use std::time::Instant;

fn main() {
    let (rows, c) = (512, 384);
    let n = rows * c;
    let x: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 / 250.0 - 2.0)
        .collect();
    let mut y = vec![0.0f32; n];
    let (mut m, mut r) = (vec![0.0f32; rows], vec![0.0f32; rows]);
    let (g, b) = (vec![1.0f32; c], vec![0.0f32; c]);
    let reps = 200;
    let t = Instant::now();
    for _ in 0..reps {
        mish_forward(&mut y, &x);
    }
    println!(
        "mish      {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        layernorm_forward(&mut y, &mut m, &mut r, &x, &g, &b, c, 1e-5);
    }
    println!(
        "layernorm {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        simnorm_forward(&mut y, &x, 8);
    }
    println!(
        "simnorm   {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        bsp_nn::host::softmax::softmax_forward(&mut y, &x, 8);
    }
    println!(
        "softmax8  {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        bsp_nn::host::softmax::softmax_forward(&mut y, &x, 384);
    }
    println!(
        "softmax384 {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        let v = vec![0.0f32; n];
        std::hint::black_box(&v);
    }
    println!(
        "vec zero  {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        for (o, &v) in y.iter_mut().zip(&x) {
            *o = v * 2.0 + 1.0;
        }
        std::hint::black_box(&y);
    }
    println!(
        "axpy      {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    let t = Instant::now();
    for _ in 0..reps {
        for (o, &v) in y.iter_mut().zip(&x) {
            let e = bsp_nn::host::kernels::exp(v.min(20.0));
            let q = e * (e + 2.0);
            *o = v * (q / (q + 2.0));
        }
        std::hint::black_box(&y);
    }
    println!(
        "mish sse  {:.2} ns/element",
        t.elapsed().as_secs_f64() * 1e9 / (reps * n) as f64
    );
    std::hint::black_box(&y);
}
