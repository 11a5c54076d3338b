//! Warm inference of the two models compiled into the server, the way the occupancy worker
//! runs them (one graph per forward pass, eval mode, the model's own neighbourhoods): the
//! fleet model (kNN graphs) and the two-robot model (complete graphs) on the same graphs of
//! 100 nodes (a two-robot cycle) and 500 nodes (the cap a ten-robot T1 cycle reaches). The
//! models take turns graph by graph, so both see the same state of the machine and the ratios
//! come from one run. Prints p50 / p90 / p99 / max per model and size, the ratios, and the
//! load average before and after.
//!
//! `cargo bench -p fusion-server --bench shipped_inference` (`CPML_BENCH_RUNS`, default 1000)

use std::time::Instant;

use candle_core::{Device, Tensor};
use gnn::{Model, Pass};
use rand::{Rng, SeedableRng};

const WARM_UP: usize = 20;

/// Node features for `n` voxels: standard normal, except the centroid (features 3–5, what the
/// neighbourhoods are built from) spread over a 12 m × 12 m × 2 m hall.
fn graph(n: usize, width: usize, seed: u64) -> Tensor {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let normal = rand_distr::StandardNormal;
    let mut x = Vec::with_capacity(n * width);
    for _ in 0..n {
        for f in 0..width {
            x.push(match f {
                3 | 4 => rng.random_range(-6.0f32..6.0),
                5 => rng.random_range(0.0f32..2.0),
                _ => rng.sample::<f32, _>(normal),
            });
        }
    }
    Tensor::from_vec(x, (n, width), &Device::Cpu).expect("shape matches the data")
}

struct Timed {
    name: &'static str,
    model: Model,
    ms: Vec<f64>,
}

fn main() {
    gnn::tune_process();
    let runs: usize = std::env::var("CPML_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(1000);
    let load = |bytes, origin| Model::from_bytes(bytes, None, origin, &Device::Cpu).expect("the shipped models load");
    let mut models = [
        Timed { name: "fleet", model: load(fusion_server::occupancy::SHIPPED_FLEET_MODEL, "fleet"), ms: Vec::new() },
        Timed { name: "two-robot", model: load(fusion_server::occupancy::SHIPPED_MODEL, "two-robot"), ms: Vec::new() },
    ];
    for m in &models {
        println!("{}: {}", m.name, m.model.spec());
    }
    println!("load average before: {}", cpml_stats::load_average());
    println!("| model | nodes | runs | p50 ms | p90 ms | p99 ms | max ms |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let mut ratios = Vec::new();
    for n in [100, 500] {
        // both take 16 features (T1): one graph for both
        let x = graph(n, models[0].model.in_features(), n as u64);
        for m in models.iter_mut() {
            m.ms.clear();
        }
        for round in 0..WARM_UP + runs {
            for m in models.iter_mut() {
                let t = Instant::now();
                m.model.forward(&x, Pass::Eval).expect("forward pass");
                if round >= WARM_UP {
                    m.ms.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        let mut quantiles = Vec::new();
        for m in models.iter_mut() {
            m.ms.sort_by(f64::total_cmp);
            let q = |p| cpml_stats::quantile(&m.ms, p).expect("runs > 0");
            let (p50, p90, p99, max) = (q(0.5), q(0.9), q(0.99), m.ms[m.ms.len() - 1]);
            println!("| {} | {n} | {runs} | {p50:.2} | {p90:.2} | {p99:.2} | {max:.2} |", m.name);
            quantiles.push((p50, p99));
        }
        ratios.push((n, quantiles[1].0 / quantiles[0].0, quantiles[1].1 / quantiles[0].1, quantiles[0].1));
    }
    for (n, p50, p99, fleet_p99) in ratios {
        let goal = if n == 100 { 2.0 } else { 10.0 };
        let verdict = if fleet_p99 <= goal { "meets" } else { "misses" };
        println!(
            "{n} nodes: the two-robot (complete-graph) model takes {p50:.1}× the fleet model at p50, {p99:.1}× at p99; the fleet model's p99 {verdict} the {goal} ms goal"
        );
    }
    println!("load average after: {}", cpml_stats::load_average());
}
