//! Whole-network inference (eval) of the GATv2 models at N = 100 and 500 nodes (thesis anchor:
//! 5 ms mean on a GPU; goals here: Standard ≤ 1 ms at 100, ≤ 15 ms at 500), and one training
//! step's forward + backward of Standard GATv2 T3 at 250 nodes.

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use criterion::{criterion_group, criterion_main, Criterion};
use gnn::gatv2::{Gatv2Config, Gatv2Net};
use gnn::{training_rng, Pass};

fn bench(c: &mut Criterion) {
    gnn::fix_thread_count();
    let dev = Device::Cpu;
    let mut g = c.benchmark_group("gatv2_models");
    g.sample_size(20);
    for (name, config) in [("standard", Gatv2Config::standard(17)), ("complex", Gatv2Config::complex(17))] {
        let varmap = VarMap::new();
        let net = Gatv2Net::fresh(config, &varmap, &dev).unwrap();
        for n in [100, 500] {
            let x = Tensor::randn(0f32, 1.0, (n, 17), &dev).unwrap();
            g.bench_function(format!("{name}_t3_forward_n{n}"), |b| b.iter(|| net.forward(&x, Pass::Eval).unwrap()));
        }
    }
    let varmap = VarMap::new();
    let net = Gatv2Net::fresh(Gatv2Config::standard(17), &varmap, &dev).unwrap();
    let x = Tensor::randn(0f32, 1.0, (250, 17), &dev).unwrap();
    let mut rng = training_rng(1);
    g.bench_function("standard_t3_train_step_n250", |b| {
        b.iter(|| net.forward(&x, Pass::Train(&mut rng)).unwrap().sqr().unwrap().sum_all().unwrap().backward().unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
