//! Training throughput on a real dataset: one epoch's steps over part of the training split,
//! extrapolated to the whole split (the goal: Standard GATv2 T3, ≈ 14 K graphs, ≤ 60 s).
//!
//!     cpml dataset build --window 3 --out data/t3
//!     CPML_BENCH_DATA=data/t3 cargo bench -p trainer --bench epoch
//!
//! `CPML_BENCH_GRAPHS` (default 1600) sets the graphs timed; `CPML_BENCH_ARCH` the architecture,
//! `CPML_BENCH_EDGES` its graphs (`complete`, `knn:16`), and `CPML_BENCH_RESIDUAL=1` /
//! `CPML_BENCH_EDGE_OFFSETS=1` the options of `cpml train --residual` / `--edge-offsets`, and
//! `CPML_BENCH_SHARDS` those of `--shards` (default 1). The
//! shipped fleet model's configuration on T3:
//!
//!     cpml dataset build --window 3 --features fleet --out data/t3-fleet
//!     CPML_BENCH_DATA=data/t3-fleet CPML_BENCH_EDGES=knn:16 CPML_BENCH_RESIDUAL=1 \
//!         CPML_BENCH_EDGE_OFFSETS=1 cargo bench -p trainer --bench epoch

use std::time::Instant;

use candle_core::Device;
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use dataset::protocol::Split;
use gnn::{Arch, Edges, Model, ModelSpec};
use trainer::data::{load_split, FeatureView, Sample};
use trainer::fit::{train_step, LossWeights, TrainConfig};

fn main() {
    gnn::tune_process();
    let shards: usize = std::env::var("CPML_BENCH_SHARDS").ok().map_or(Ok(1), |v| v.parse()).unwrap();
    if shards > 1 {
        gnn::tune_process_for_shards();
    }
    let Some(dir) = std::env::var_os("CPML_BENCH_DATA") else {
        eprintln!("set CPML_BENCH_DATA to a dataset directory (cpml dataset build --window 3 --out DIR)");
        std::process::exit(2);
    };
    let graphs: usize = std::env::var("CPML_BENCH_GRAPHS").ok().and_then(|v| v.parse().ok()).unwrap_or(1600);
    let arch: Arch = std::env::var("CPML_BENCH_ARCH").ok().map_or(Ok(Arch::StandardGatv2), |v| v.parse()).unwrap();
    let edges: Edges = std::env::var("CPML_BENCH_EDGES").ok().map_or(Ok(Edges::Complete), |v| v.parse()).unwrap();
    let on = |name| std::env::var(name).is_ok_and(|v| v == "1");
    let data = load_split(std::path::Path::new(&dir), Split::Train, FeatureView::Full).expect("dataset");
    let spec = ModelSpec::new(arch, data.manifest.window)
        .and_then(|s| s.with_residual(on("CPML_BENCH_RESIDUAL")))
        .and_then(|s| s.with_edges(edges))
        .and_then(|s| s.with_edge_offsets(on("CPML_BENCH_EDGE_OFFSETS")))
        .unwrap();
    let varmap = VarMap::new();
    let model = Model::fresh(spec, &varmap, None, &Device::Cpu).unwrap();
    let mut opt =
        AdamW::new(varmap.all_vars(), ParamsAdamW { lr: 1e-3, weight_decay: 0.0, ..Default::default() }).unwrap();
    let mut rng = gnn::training_rng(1);
    let weights = LossWeights::of(data.manifest.pos_weight, &TrainConfig::defaults(spec, FeatureView::Full, 1));
    // a stride that spreads the timed graphs over the split (sessions differ in size)
    let step = (data.samples.len() / graphs.max(1)).max(1);
    let mut times = Vec::new();
    for batch in data.samples.iter().step_by(step).take(graphs).collect::<Vec<_>>().chunks(16) {
        let refs: Vec<&Sample> = batch.to_vec();
        let t = Instant::now();
        train_step(&model, &mut opt, &refs, &weights, &mut rng, shards).unwrap();
        times.push((t.elapsed().as_secs_f64(), refs.len(), refs.iter().map(|s| s.nodes).sum::<usize>()));
    }
    let (seconds, timed, nodes) = times.iter().fold((0.0, 0, 0), |a, t| (a.0 + t.0, a.1 + t.1, a.2 + t.2));
    let mut per_step: Vec<f64> = times.iter().map(|t| t.0 * 1e3).collect();
    per_step.sort_by(f64::total_cmp);
    println!(
        "{spec}: {timed} graphs ({:.0} nodes each on average) in batches of 16, {shards} shard(s): {:.1} graphs/s, step median {:.1} ms",
        nodes as f64 / timed as f64,
        timed as f64 / seconds,
        per_step[per_step.len() / 2]
    );
    println!(
        "one epoch of the {} training graphs: {:.0} s (goal for Standard GATv2 T3: ≤ 60 s)",
        data.samples.len(),
        data.samples.len() as f64 * seconds / timed as f64
    );
}
