//! What `cpml eval` computes and keeps, as a library: each run's test result (and its cache,
//! `test.json`, beside the run), seeds aggregated into table rows beside the baselines, and
//! the Markdown table.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use dataset::protocol::Split;
use gnn::Model;

use crate::data::{load_split, FeatureView, SplitData};
use crate::evaluate::{
    all_occupied, density_threshold, evaluate_model, neighbourhood_points, point_threshold, tune_density_threshold,
    tune_point_threshold, DENSITY_RADIUS_M,
};
use crate::fit::TrainReport;
use crate::metrics::{Confusion, LatencySummary, Metrics, HALO_M};
use crate::TrainError;

/// The model file a training run leaves in its directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// The report a training run leaves in its directory.
pub const REPORT_FILE: &str = "report.json";
/// A run's test result, written by `cpml eval` beside its report.
pub const TEST_FILE: &str = "test.json";

/// One evaluated run.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RunResult {
    /// The run's directory.
    pub run: String,
    /// What it is, e.g. "standard-gatv2 T3" or "standard-gatv2 T3 single-robot".
    pub name: String,
    /// Its seed.
    pub seed: u64,
    /// Trainable parameters.
    pub parameters: usize,
    /// Test metrics.
    pub test: Metrics,
    /// Single-graph inference latency on the test split.
    pub latency: LatencySummary,
    /// Epochs trained and the kept one.
    pub epochs: usize,
    /// The kept epoch.
    pub best_epoch: usize,
    /// Read from the run's `test.json` (an earlier `cpml eval` on the identical test split,
    /// latency measured then) because its weights are not in the run directory.
    #[serde(default)]
    pub reused: bool,
}

/// The test split a result was measured on, from the dataset's manifest: equal counts (graphs,
/// current-frame nodes, occupied ones) of one protocol build mean the same split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SplitCounts {
    /// Temporal window.
    pub window: usize,
    /// Test graphs.
    pub graphs: usize,
    /// Current-frame nodes.
    pub nodes: usize,
    /// Occupied current-frame nodes.
    pub occupied: usize,
}

/// What `test.json` holds: a run's result and the split it was measured on.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StoredTest {
    /// The test split.
    pub split: SplitCounts,
    /// The result.
    pub result: RunResult,
}

/// A row of the table: a model (over its seeds) or a baseline.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// Model or baseline.
    pub name: String,
    /// Temporal window.
    pub window: usize,
    /// Seeds (0 for baselines, which need none).
    pub seeds: usize,
    /// Mean and sample standard deviation over seeds.
    pub f1: (f64, f64),
    /// Mean over seeds.
    pub accuracy: f64,
    /// Mean over seeds.
    pub precision: f64,
    /// Mean over seeds.
    pub recall: f64,
    /// Mean over seeds, τ = 0.15 / 0.25 / 0.35 m.
    pub distance_accuracy: [f64; 3],
    /// Mean over seeds.
    pub mean_distance_m: f64,
    /// Parameters (0 for the untrained baselines).
    pub parameters: usize,
    /// Mean latency over seeds, ms (mean, p95, p99).
    pub latency_ms: Option<[f64; 3]>,
    /// Summed confusion counts over seeds: TN, FP, FN, TP.
    pub confusion: [u64; 4],
    /// Mean over seeds, per class present.
    pub class_recall: BTreeMap<String, f64>,
    /// Mean over seeds.
    pub halo_false_alarm_rate: f64,
    /// Mean over seeds.
    pub far_false_alarm_rate: f64,
    /// F1 per layout (generated layouts together), mean over seeds.
    pub f1_by_layout: BTreeMap<String, f64>,
    /// F1 per fleet size (robots in the session), mean over the seeds that have it (results
    /// from before it was kept have none).
    pub f1_by_robots: BTreeMap<usize, f64>,
}

/// The mean F1 per key over the results that hold the key.
fn mean_f1<'a, K: Ord + Clone + 'a>(maps: impl Iterator<Item = &'a BTreeMap<K, Confusion>>) -> BTreeMap<K, f64> {
    let mut sums: BTreeMap<K, (f64, f64)> = BTreeMap::new();
    for map in maps {
        for (k, c) in map {
            let (sum, n) = sums.entry(k.clone()).or_default();
            *sum += c.f1();
            *n += 1.0;
        }
    }
    sums.into_iter().map(|(k, (sum, n))| (k, sum / n)).collect()
}

impl Row {
    /// The row of `results` (metrics, parameters, latency) over seeds.
    pub fn of(
        name: String,
        window: usize,
        seeds: usize,
        results: &[(&Metrics, usize, Option<&LatencySummary>)],
    ) -> Row {
        let n = results.len().max(1) as f64;
        let mean = |f: &dyn Fn(&Metrics) -> f64| results.iter().map(|(m, _, _)| f(m)).sum::<f64>() / n;
        let f1 = mean(&|m| m.f1);
        let sd = if results.len() > 1 {
            (results.iter().map(|(m, _, _)| (m.f1 - f1).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        let latency = results.iter().map(|(_, _, l)| *l).collect::<Option<Vec<_>>>().map(|ls| {
            let k = ls.len().max(1) as f64;
            [
                ls.iter().map(|l| l.mean_ms).sum::<f64>() / k,
                ls.iter().map(|l| l.p95_ms).sum::<f64>() / k,
                ls.iter().map(|l| l.p99_ms).sum::<f64>() / k,
            ]
        });
        let mut confusion = [0u64; 4];
        for (m, _, _) in results {
            let c = m.confusion;
            for (a, b) in confusion.iter_mut().zip([c.tn, c.fp, c.fn_, c.tp]) {
                *a += b;
            }
        }
        let mut class_recall: BTreeMap<String, f64> = BTreeMap::new();
        for (m, _, _) in results {
            for (class, recall) in &m.class_recall {
                *class_recall.entry(class.clone()).or_default() += recall / n;
            }
        }
        Row {
            name,
            window,
            seeds,
            f1: (f1, sd),
            accuracy: mean(&|m| m.accuracy),
            precision: mean(&|m| m.precision),
            recall: mean(&|m| m.recall),
            distance_accuracy: [0, 1, 2].map(|k| mean(&|m| m.distance_accuracy[k])),
            mean_distance_m: mean(&|m| m.mean_distance_m),
            parameters: results.first().map_or(0, |r| r.1),
            latency_ms: latency,
            confusion,
            class_recall,
            halo_false_alarm_rate: mean(&|m| m.halo_false_alarm_rate),
            far_false_alarm_rate: mean(&|m| m.far_false_alarm_rate),
            f1_by_layout: mean_f1(results.iter().map(|(m, _, _)| &m.by_layout)),
            f1_by_robots: mean_f1(results.iter().map(|(m, _, _)| &m.by_robots)),
        }
    }
}

/// What `cpml eval` writes to eval.json.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    /// Models (averaged over seeds) and baselines, per window.
    pub rows: Vec<Row>,
    /// Every run on its own.
    pub runs: Vec<RunResult>,
    /// The tuned point-count threshold per window.
    pub point_thresholds: BTreeMap<usize, f32>,
    /// The tuned density threshold per window (points within the density radius).
    #[serde(default)]
    pub density_thresholds: BTreeMap<usize, f32>,
    /// Where the data came from (the reports' dataset directories).
    pub data: BTreeMap<usize, String>,
    /// What the numbers are.
    pub note: String,
}

/// Splits of one dataset, each loaded once.
#[derive(Default)]
struct SplitCache(BTreeMap<(Split, bool), SplitData>);

impl SplitCache {
    fn get(&mut self, dir: &Path, split: Split, view: FeatureView) -> Result<&SplitData, TrainError> {
        let key = (split, view == FeatureView::SingleRobot);
        if let std::collections::btree_map::Entry::Vacant(e) = self.0.entry(key) {
            e.insert(load_split(dir, split, view)?);
        }
        Ok(&self.0[&key])
    }
}

/// What a run is, e.g. "standard-gatv2 T3", "standard-gatv2 residual T3 single-robot" or
/// "standard-gatv2 residual T1 knn:16 +offsets 2 shards robot×4": runs of one name are seeds of
/// one configuration.
pub fn run_name(r: &TrainReport) -> String {
    let res = if r.config.spec.residual { " residual" } else { "" };
    let mut base = format!("{}{res} T{}", r.config.spec.arch, r.config.spec.window);
    if r.config.spec.edges != gnn::Edges::Complete {
        base += &format!(" {}", r.config.spec.edges);
    }
    if r.config.spec.edge_offsets {
        base += " +offsets";
    }
    if r.config.shards > 1 {
        base += &format!(" {} shards", r.config.shards);
    }
    for (class, weight) in &r.config.class_weights {
        base += &format!(" {class}×{weight}");
    }
    match r.config.view {
        FeatureView::Full => base,
        FeatureView::SingleRobot => format!("{base} single-robot"),
    }
}

/// A run without its weights: its `test.json`, if that was measured on this test split.
fn reuse_test(run_dir: &Path, split: SplitCounts, log: &mut dyn FnMut(String)) -> Result<RunResult, TrainError> {
    let path = run_dir.join(TEST_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| {
        TrainError::Report(format!(
            "{}: no {MODEL_FILE} to evaluate and no {TEST_FILE} from an earlier evaluation ({e})",
            run_dir.display()
        ))
    })?;
    let stored: StoredTest = serde_json::from_str(&text)
        .map_err(|e| TrainError::Report(format!("{}: not a stored test result: {e}", path.display())))?;
    if stored.split != split {
        return Err(TrainError::Report(format!(
            "{}: measured on a test split of {:?}, but this dataset's is {:?}; its {MODEL_FILE} is needed to evaluate it",
            path.display(),
            stored.split,
            split
        )));
    }
    log(format!("{}: no {MODEL_FILE}; reusing its earlier test result", run_dir.display()));
    Ok(RunResult { run: run_dir.display().to_string(), reused: true, ..stored.result })
}

/// Reads a run's `report.json`.
pub fn read_report(dir: &Path) -> Result<TrainReport, TrainError> {
    let path = dir.join(REPORT_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| io_error(&path, source))?;
    serde_json::from_str(&text)
        .map_err(|e| TrainError::Report(format!("{}: not a training report: {e}", path.display())))
}

/// Writes `value` as pretty JSON to `path`.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| TrainError::Report(e.to_string()))?;
    std::fs::write(path, text).map_err(|source| io_error(path, source))
}

fn io_error(path: &Path, source: std::io::Error) -> TrainError {
    TrainError::Io { path: path.display().to_string(), source }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalSpec {
    /// Training run directories (each with report.json, and model.safetensors or test.json).
    pub runs: Vec<PathBuf>,
    /// Dataset directories, one per window (default: the directory each report names).
    pub data: Vec<PathBuf>,
    /// Graphs timed one by one for the inference latency.
    pub latency_graphs: usize,
}

/// Evaluates every run on its window's test split beside the baselines, aggregating seeds into
/// rows. A run is refused unless trained on the same protocol build as the dataset (training
/// graphs and pos_weight from its manifest). Each run evaluated from its weights leaves its
/// result in its `test.json`; one without weights reuses that, if it was measured on a test
/// split of the same counts. `log` gets one line per run.
pub fn evaluate_runs(spec: &EvalSpec, log: &mut dyn FnMut(String)) -> Result<EvalReport, TrainError> {
    let mut reports = Vec::new();
    for dir in &spec.runs {
        reports.push((dir.clone(), read_report(dir)?));
    }
    // the dataset of each window: --data, else the directory the window's first report names
    let mut data: BTreeMap<usize, String> = BTreeMap::new();
    let mut manifests = BTreeMap::new();
    for dir in &spec.data {
        let manifest = dataset::builder::read_manifest(dir)?;
        let window = manifest.window;
        if let Some(prior) = data.insert(window, dir.display().to_string()) {
            return Err(TrainError::Report(format!(
                "data: {prior} and {} are both T{window} datasets; give one per window",
                dir.display()
            )));
        }
        manifests.insert(window, manifest);
    }
    for (_, r) in &reports {
        let window = r.config.spec.window;
        if let std::collections::btree_map::Entry::Vacant(e) = manifests.entry(window) {
            e.insert(dataset::builder::read_manifest(Path::new(&r.data))?);
            data.insert(window, r.data.clone());
        }
    }
    for (dir, r) in &reports {
        let m = &manifests[&r.config.spec.window];
        let train_graphs = m.splits.get(&Split::Train).map_or(0, |s| s.graphs);
        if !(train_graphs == r.train_graphs && (m.pos_weight - r.pos_weight).abs() < 1e-9) {
            return Err(TrainError::Report(format!(
                "{}: trained on {} ({} training graphs, pos_weight {:.6}), which is not the T{} dataset {} ({} \
             training graphs, pos_weight {:.6}); evaluate one protocol build per window",
                dir.display(),
                r.data,
                r.train_graphs,
                r.pos_weight,
                r.config.spec.window,
                data[&r.config.spec.window],
                train_graphs,
                m.pos_weight
            )));
        }
    }
    let mut rows = Vec::new();
    let mut runs = Vec::new();
    let mut point_thresholds = BTreeMap::new();
    let mut density_thresholds = BTreeMap::new();
    for (&window, dir) in &data {
        let dir = Path::new(dir);
        let mut splits = SplitCache::default();
        let validation = &splits.get(dir, Split::Validation, FeatureView::Full)?.samples;
        let (threshold, density) = (tune_point_threshold(validation), tune_density_threshold(validation));
        let test = splits.get(dir, Split::Test, FeatureView::Full)?;
        point_thresholds.insert(window, threshold);
        density_thresholds.insert(window, density);
        rows.push(Row::of("all occupied".into(), window, 0, &[(&all_occupied(&test.samples), 0, None)]));
        rows.push(Row::of(
            format!("≥ {threshold} points (tuned on validation)"),
            window,
            0,
            &[(&point_threshold(&test.samples, threshold), 0, None)],
        ));
        let test_density: Vec<Vec<f32>> = test.samples.iter().map(neighbourhood_points).collect();
        rows.push(Row::of(
            format!("≥ {density} points within {DENSITY_RADIUS_M} m (tuned on validation)"),
            window,
            0,
            &[(&density_threshold(&test.samples, &test_density, density), 0, None)],
        ));
        let mut by_name: BTreeMap<String, Vec<RunResult>> = BTreeMap::new();
        let split = manifests[&window].splits.get(&Split::Test).map_or(
            SplitCounts { window, graphs: 0, nodes: 0, occupied: 0 },
            |s| SplitCounts { window, graphs: s.graphs, nodes: s.nodes, occupied: s.occupied },
        );
        for (run_dir, r) in reports.iter().filter(|(_, r)| r.config.spec.window == window) {
            let result = if run_dir.join(MODEL_FILE).exists() {
                let samples = splits.get(dir, Split::Test, r.config.view)?;
                let model = Model::load(&run_dir.join(MODEL_FILE), Some(r.config.spec), &Device::Cpu)?;
                log(format!(
                    "evaluating {} (seed {}) on {} test graphs",
                    run_name(r),
                    r.config.seed,
                    samples.samples.len()
                ));
                let (test, latency) = evaluate_model(&model, &samples.samples, spec.latency_graphs)?;
                let result = RunResult {
                    run: run_dir.display().to_string(),
                    name: run_name(r),
                    seed: r.config.seed,
                    parameters: r.parameters,
                    test,
                    latency,
                    epochs: r.history.len(),
                    best_epoch: r.best_epoch,
                    reused: false,
                };
                let stored = StoredTest { split, result: result.clone() };
                write_json(&run_dir.join(TEST_FILE), &stored)?;
                result
            } else {
                reuse_test(run_dir, split, log)?
            };
            by_name.entry(run_name(r)).or_default().push(result);
        }
        let mut order: Vec<&String> = by_name.keys().collect();
        let rank = |n: &str| gnn::Arch::ALL.iter().position(|a| n.starts_with(a.name())).unwrap_or(9);
        order.sort_by_key(|n| (rank(n), n.contains("single-robot")));
        for name in order {
            let results = &by_name[name];
            let entries: Vec<_> = results.iter().map(|r| (&r.test, r.parameters, Some(&r.latency))).collect();
            rows.push(Row::of(name.clone(), window, results.len(), &entries));
        }
        runs.extend(by_name.into_values().flatten());
    }
    Ok(EvalReport {
        rows,
        runs,
        point_thresholds,
        density_thresholds,
        data,
        note: "Simulated data (SPEC §6.5): the thesis's figures come from real radar; these do not compare one to one."
            .into(),
    })
}

/// The table: per window, baselines first, then models (mean ± sd over seeds).
pub fn markdown(report: &EvalReport) -> String {
    let mut s = String::from(
        "| window | model | seeds | F1 | Δ F1 vs best baseline | accuracy | precision | recall | dist. acc. 0.15 / 0.25 / 0.35 m | mean dist. | params | F1 / 1 K params | latency mean / p95 / p99 |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    // the best of the baselines on the same split: the untrained ones and the voxel MLP
    let best_baseline = |w: usize| {
        let rows = report.rows.iter().filter(|r| r.window == w && (r.seeds == 0 || r.name.starts_with("voxel-mlp")));
        rows.map(|r| r.f1.0).fold(0.0f64, f64::max)
    };
    for r in &report.rows {
        let pct = |v: f64| format!("{:.1} %", 100.0 * v);
        let delta = if r.seeds > 0 && !r.name.starts_with("voxel-mlp") {
            format!("{:+.1}", 100.0 * (r.f1.0 - best_baseline(r.window)))
        } else {
            "–".into()
        };
        let f1 = if r.seeds > 1 { format!("{} ± {:.1}", pct(r.f1.0), 100.0 * r.f1.1) } else { pct(r.f1.0) };
        let per_k = if r.parameters > 0 {
            format!("{:.3}", 100.0 * r.f1.0 / (r.parameters as f64 / 1e3))
        } else {
            "–".into()
        };
        let latency = r.latency_ms.map_or("–".into(), |l| format!("{:.2} / {:.2} / {:.2} ms", l[0], l[1], l[2]));
        s += &format!(
            "| T{} | {} | {} | {} | {} | {} | {} | {} | {} / {} / {} | {:.3} m | {} | {} | {} |\n",
            r.window,
            r.name,
            if r.seeds == 0 { "–".into() } else { r.seeds.to_string() },
            f1,
            delta,
            pct(r.accuracy),
            pct(r.precision),
            pct(r.recall),
            pct(r.distance_accuracy[0]),
            pct(r.distance_accuracy[1]),
            pct(r.distance_accuracy[2]),
            r.mean_distance_m,
            if r.parameters > 0 { r.parameters.to_string() } else { "–".into() },
            per_k,
            latency
        );
    }
    s += "\nΔ F1: percentage points above the best baseline of the window (all occupied, the tuned point-count \
          and density thresholds, the voxel MLP). F1 per 1 K parameters is in F1 percentage points. Latency: one \
          graph at a time, CPU, eval mode.\n";
    s += &breakdown(report);
    let reused: Vec<&str> = report.runs.iter().filter(|r| r.reused).map(|r| r.run.as_str()).collect();
    if !reused.is_empty() {
        s += &format!(
            "\n{} of {} runs come from their `{TEST_FILE}` (evaluated earlier on the identical test split, latency \
             measured then; their weights were not at hand): {}.\n",
            reused.len(),
            report.runs.len(),
            reused.join(", ")
        );
    }
    s
}

/// The second table: F1 per layout, recall per class, false alarms in and beyond the halo.
fn breakdown(report: &EvalReport) -> String {
    let layouts: std::collections::BTreeSet<&String> = report.rows.iter().flat_map(|r| r.f1_by_layout.keys()).collect();
    let classes: std::collections::BTreeSet<&String> = report.rows.iter().flat_map(|r| r.class_recall.keys()).collect();
    // a split of one fleet size has nothing to break down
    let fleets: std::collections::BTreeSet<usize> =
        report.rows.iter().flat_map(|r| r.f1_by_robots.keys().copied()).collect();
    let fleets: Vec<usize> = if fleets.len() > 1 { fleets.into_iter().collect() } else { Vec::new() };
    let mut head = String::from("| window | model |");
    for l in &layouts {
        head += &format!(" F1 {l} |");
    }
    for n in &fleets {
        head += &format!(" F1 {n} robots |");
    }
    for c in &classes {
        head += &format!(" recall {c} |");
    }
    head += &format!(" false alarms ≤ {HALO_M} m of an object | beyond |\n");
    let columns = 2 + layouts.len() + fleets.len() + classes.len() + 2;
    let mut s = format!("\n{head}|{}\n", " --- |".repeat(columns));
    let pct = |v: Option<&f64>| v.map_or("–".into(), |v| format!("{:.1} %", 100.0 * v));
    for r in &report.rows {
        s += &format!("| T{} | {} |", r.window, r.name);
        for l in &layouts {
            s += &format!(" {} |", pct(r.f1_by_layout.get(*l)));
        }
        for n in &fleets {
            s += &format!(" {} |", pct(r.f1_by_robots.get(n)));
        }
        for c in &classes {
            s += &format!(" {} |", pct(r.class_recall.get(*c)));
        }
        s += &format!(" {} | {} |\n", pct(Some(&r.halo_false_alarm_rate)), pct(Some(&r.far_false_alarm_rate)));
    }
    s += &format!(
        "\nF1 per layout: the test split's sessions by layout, every generated layout together; per fleet size: by \
         the robots in the session (– for results kept before it was measured). False alarms: the \
         share of unoccupied voxels called occupied, within {HALO_M} m of an occupied voxel of the same frame (the \
         halo, where ghosts gather) and farther.\n"
    );
    s
}
