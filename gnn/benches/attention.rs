//! The fused GATv2 attention kernel on complete graphs (H = 4, C = 16, as in Standard GATv2):
//! forward at N = 100 and 500, forward + backward at 500, and the composed reference at 100
//! for the ratio, and forward + backward over a batch of 16 graphs of 320 nodes (a Standard
//! GATv2 T3 training step's attention layer).

use candle_core::{DType, Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use gnn::attention::{batched_complete_gatv2, complete_gatv2, complete_gatv2_composed, CompleteGatv2};

fn inputs(n: usize) -> (Tensor, Tensor, Tensor) {
    let dev = Device::Cpu;
    let r = |shape: &[usize]| Tensor::randn(0f32, 1.0, shape, &dev).unwrap().to_dtype(DType::F32).unwrap();
    (r(&[n, 4, 16]), r(&[n, 4, 16]), r(&[4, 16]))
}

fn bench(c: &mut Criterion) {
    gnn::tune_process();
    let mut g = c.benchmark_group("gatv2_attention");
    g.sample_size(20);
    for n in [100, 500] {
        let (xl, xr, att) = inputs(n);
        g.bench_function(format!("fused_forward_n{n}"), |b| {
            b.iter(|| complete_gatv2(&xl, &xr, &att, CompleteGatv2::eval(0.2)).unwrap())
        });
    }
    let (xl, xr, att) = inputs(100);
    g.bench_function("composed_forward_n100", |b| {
        b.iter(|| complete_gatv2_composed(&xl, &xr, &att, 0.2, None).unwrap())
    });
    let (xl, xr, att) = inputs(500);
    let (xl, xr, att) =
        (Var::from_tensor(&xl).unwrap(), Var::from_tensor(&xr).unwrap(), Var::from_tensor(&att).unwrap());
    let op = CompleteGatv2 { negative_slope: 0.2, dropout: 0.2, seed: Some(1) };
    g.bench_function("fused_forward_backward_n500", |b| {
        b.iter(|| {
            let out = complete_gatv2(xl.as_tensor(), xr.as_tensor(), att.as_tensor(), op).unwrap();
            out.sum_all().unwrap().backward().unwrap()
        })
    });
    let (xl, xr, att) = inputs(16 * 320);
    let (xl, xr, att) =
        (Var::from_tensor(&xl).unwrap(), Var::from_tensor(&xr).unwrap(), Var::from_tensor(&att).unwrap());
    let offsets: Vec<usize> = (0..=16).map(|g| g * 320).collect();
    g.bench_function("fused_forward_backward_16x320", |b| {
        b.iter(|| {
            let out = batched_complete_gatv2(xl.as_tensor(), xr.as_tensor(), att.as_tensor(), op, &offsets).unwrap();
            out.sum_all().unwrap().backward().unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
