//! Whole-network inference (eval) of the three architectures at N = 100 and 500 nodes (thesis
//! anchor: 5 ms mean on a GPU; goals here: Standard ≤ 1 ms at 100, ≤ 15 ms at 500), one
//! training step's forward + backward of Standard GATv2 T3 at 250 nodes, Standard GATv2 +
//! residual T1 on complete and kNN-16 graphs (inference at 100 / 500, a training step of
//! 16 × 320 nodes), ECC T1 on complete graphs and on kNN-16 with offsets (inference at
//! 100 / 500), building the kNN-16 neighbourhoods alone at 100 / 500 nodes (every kNN forward
//! pays it first), and the peak heap an
//! ECC forward pass allocates at N = 500 (per-edge weight matrices would need N²·64·64 floats).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use criterion::{criterion_group, criterion_main, Criterion};
use gnn::neighbourhood::Neighbours;
use gnn::{training_rng, Arch, Edges, Model, ModelSpec, Pass};
use rand::Rng;

/// The system allocator, counting the bytes in use and their peak.
struct Counting;

static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = IN_USE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn model(arch: Arch) -> Model {
    let spec = ModelSpec::new(arch, 3).unwrap();
    Model::fresh(spec, &VarMap::new(), None, &Device::Cpu).unwrap()
}

/// Peak heap above the baseline while `f` runs, MiB.
fn peak_mib(f: impl FnOnce()) -> f64 {
    let base = IN_USE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    f();
    (PEAK.load(Ordering::Relaxed) - base) as f64 / (1024.0 * 1024.0)
}

fn bench(c: &mut Criterion) {
    gnn::tune_process();
    let dev = Device::Cpu;
    for arch in Arch::GNNS {
        let net = model(arch);
        for n in [100, 500] {
            let x = Tensor::randn(0f32, 1.0, (n, 17), &dev).unwrap();
            let mib = peak_mib(|| {
                net.forward(&x, Pass::Eval).unwrap();
            });
            println!("{arch} T3 forward at N = {n}: peak heap {mib:.1} MiB");
        }
    }
    println!(
        "(per-edge 64×64 weight matrices at N = 500 would take {:.0} MiB per layer)",
        (500.0 * 499.0 * 64.0 * 64.0 * 4.0) / (1024.0 * 1024.0)
    );
    let mut g = c.benchmark_group("models");
    g.sample_size(20);
    for arch in Arch::GNNS {
        let net = model(arch);
        for n in [100, 500] {
            let x = Tensor::randn(0f32, 1.0, (n, 17), &dev).unwrap();
            g.bench_function(format!("{arch}_t3_forward_n{n}"), |b| b.iter(|| net.forward(&x, Pass::Eval).unwrap()));
        }
    }
    let net = model(Arch::StandardGatv2);
    let x = Tensor::randn(0f32, 1.0, (250, 17), &dev).unwrap();
    let mut rng = training_rng(1);
    g.bench_function("standard-gatv2_t3_train_step_n250", |b| {
        b.iter(|| net.forward(&x, Pass::Train(&mut rng)).unwrap().sqr().unwrap().sum_all().unwrap().backward().unwrap())
    });
    // the shipped fleet model's shape (Standard + residual, T1) and ECC T1 on complete graphs
    // and on kNN-16 neighbourhoods (built inside the forward pass, as the server runs it)
    let t1 = |arch| ModelSpec::new(arch, 1).unwrap();
    let ecc_knn = t1(Arch::Ecc).with_edges(Edges::Knn(16)).unwrap().with_edge_offsets(true).unwrap();
    for (name, spec) in [("ecc_t1_complete", t1(Arch::Ecc)), ("ecc_t1_knn16-offsets", ecc_knn)] {
        let net = Model::fresh(spec, &VarMap::new(), None, &dev).unwrap();
        for n in [100, 500] {
            let x = Tensor::randn(0f32, 1.0, (n, 16), &dev).unwrap();
            g.bench_function(format!("{name}_forward_n{n}"), |b| b.iter(|| net.forward(&x, Pass::Eval).unwrap()));
        }
    }
    for n in [100usize, 500] {
        // centroids over a 12 m × 12 m × 2 m hall, as the shipped-inference bench draws them
        let mut rng = training_rng(n as u64);
        let centroids: Vec<[f32; 3]> = (0..n)
            .map(|_| [rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0), rng.random_range(0.0..2.0)])
            .collect();
        g.bench_function(format!("knn16_neighbourhoods_n{n}"), |b| b.iter(|| Neighbours::knn(&centroids, &[0, n], 16)));
    }
    for edges in [Edges::Complete, Edges::Knn(16)] {
        let spec = t1(Arch::StandardGatv2).with_residual(true).unwrap().with_edges(edges).unwrap();
        let net = Model::fresh(spec, &VarMap::new(), None, &dev).unwrap();
        for n in [100, 500] {
            let x = Tensor::randn(0f32, 1.0, (n, 16), &dev).unwrap();
            let name = format!("standard-gatv2-res_t1_{}_forward_n{n}", edges.to_string().replace(':', ""));
            g.bench_function(name, |b| b.iter(|| net.forward(&x, Pass::Eval).unwrap()));
        }
        let x = Tensor::randn(0f32, 1.0, (16 * 320, 16), &dev).unwrap();
        let offsets: Vec<usize> = (0..=16).map(|k| k * 320).collect();
        let mut rng = training_rng(1);
        let name = format!("standard-gatv2-res_t1_{}_train_step_16x320", edges.to_string().replace(':', ""));
        g.bench_function(name, |b| {
            b.iter(|| {
                let logits = net.forward_batch(&x, &offsets, Pass::Train(&mut rng)).unwrap();
                logits.sqr().unwrap().sum_all().unwrap().backward().unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
