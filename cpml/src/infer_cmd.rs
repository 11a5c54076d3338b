//! `cpml infer`: one graph through a model file, logits out as JSON (for checking PyG-trained
//! weights, scripting, and debugging a model outside the server).

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{Device, Tensor};

use gnn::{Arch, Edges, Model, ModelSpec, Pass};

/// Which model: architecture and temporal window (shared by `infer`, `train` and `eval`).
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Architecture: standard-gatv2, complex-gatv2, ecc (or the voxel-mlp baseline).
    #[arg(long, value_parser = clap::builder::ValueParser::new(parse_arch))]
    pub arch: Arch,
    /// Temporal window the model is for: 1 (16 features) or 3 / 5 (17 features).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["1", "3", "5"]))]
    pub window: String,
    /// GATv2 with residual convolutions (PyG `GATv2Conv(residual=True)`; not SPEC §6.1's
    /// definition, see docs/models.md).
    #[arg(long)]
    pub residual: bool,
    /// Graph edges: complete (the thesis's), knn:K (each node's K nearest nodes by centroid
    /// and itself) or radius:R[:K] (the nodes within R metres, at most K = 32 of them, nearest
    /// first, and itself); neighbourhoods for the GATv2 and ECC models.
    #[arg(long, default_value = "complete", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<Edges>()))]
    pub edges: Edges,
    /// Neighbourhood GATv2 or ECC: the sources' offsets from the target (metres) as edge
    /// attributes (PyG `GATv2Conv(edge_dim=3, fill_value=0.0)`; ECC's edge network takes
    /// `[h_i ‖ h_j ‖ p_j − p_i]`).
    #[arg(long)]
    pub edge_offsets: bool,
}

fn parse_arch(s: &str) -> Result<Arch, gnn::UnknownArch> {
    s.parse()
}

impl ModelArgs {
    pub fn spec(&self) -> anyhow::Result<ModelSpec> {
        Ok(ModelSpec::new(self.arch, self.window.parse()?)?
            .with_residual(self.residual)?
            .with_edges(self.edges)?
            .with_edge_offsets(self.edge_offsets)?)
    }
}

/// What a model file is, for commands that load one: checks on what the file says it is, or
/// for a file that does not say (older builds, PyG), what it is.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelCheckArgs {
    /// Architecture (with --window): standard-gatv2, complex-gatv2, ecc, voxel-mlp.
    #[arg(long, value_parser = clap::builder::ValueParser::new(parse_arch))]
    pub arch: Option<Arch>,
    /// Temporal window (with --arch): 1, 3 or 5.
    #[arg(long)]
    pub window: Option<usize>,
    /// Residual GATv2 convolutions (with --arch and --window).
    #[arg(long)]
    pub residual: bool,
    /// Graph edges (with --arch and --window): complete, knn:K or radius:R[:K]. A file that says its own
    /// edges is checked against this only when it names neighbourhoods.
    #[arg(long, value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<Edges>()))]
    pub edges: Option<Edges>,
    /// The sources' relative offsets as edge attributes (with --edges knn:K or radius:R).
    #[arg(long)]
    pub edge_offsets: bool,
}

impl ModelCheckArgs {
    /// The spec they name, if any.
    pub fn expected(&self) -> anyhow::Result<Option<ModelSpec>> {
        let residual = self.residual.then_some(true);
        ModelSpec::expected(self.arch, self.window, residual, self.edges, self.edge_offsets)
            .context("--arch / --window / --residual / --edges / --edge-offsets")
    }
}

/// Arguments of `cpml infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    #[command(flatten)]
    check: ModelCheckArgs,
    /// Model weights (.safetensors, names as in docs/models.md).
    #[arg(long)]
    model: PathBuf,
    /// The graph: `{"x": [[f0, f1, ...], ...]}`, one row of SPEC §5.5 features per node
    /// (edges implied: the complete graph, or the model's neighbourhoods of features 3–5).
    #[arg(long)]
    graph: PathBuf,
    /// Run the model this many times in this process and print the latency distribution
    /// (warm: the way the server runs it) instead of the logits.
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(1..=100_000))]
    repeat: Option<u32>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct GraphJson {
    x: Vec<Vec<f32>>,
}

/// Reads a graph file into `[N, F]` features; errors say what is wrong and where.
fn read_graph(path: &std::path::Path) -> anyhow::Result<Tensor> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let g: GraphJson = serde_json::from_str(&text)
        .with_context(|| format!("{}: expected {{\"x\": [[numbers, ...], ...]}}", path.display()))?;
    let width = g.x.first().map_or(0, Vec::len);
    if let Some(i) = g.x.iter().position(|row| row.len() != width) {
        anyhow::bail!("{}: node {i} has {} features, node 0 has {width}", path.display(), g.x[i].len());
    }
    let n = g.x.len();
    let flat: Vec<f32> = g.x.into_iter().flatten().collect();
    Ok(Tensor::from_vec(flat, (n, width), &Device::Cpu)?)
}

pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let expected = args.check.expected()?;
    let x = read_graph(&args.graph)?;
    let check = |spec: ModelSpec| {
        gnn::check_features(&x, spec.in_features()).with_context(|| format!("{} (for {spec})", args.graph.display()))
    };
    // the graph first when the flags name the model: a T3 graph given to a T1 model is the
    // graph's problem, not the file's
    if let Some(spec) = expected {
        check(spec)?;
    }
    let net = Model::load(&args.model, expected, &Device::Cpu)?;
    check(net.spec())?;
    let run = || -> anyhow::Result<Vec<f32>> {
        let logits = net.forward(&x, Pass::Eval).with_context(|| format!("{}", args.graph.display()))?;
        Ok(logits.to_vec1::<f32>()?)
    };
    let logits = run()?; // also the warm-up of a timing
    let Some(repeat) = args.repeat else {
        println!("{}", serde_json::json!({ "logits": logits }));
        return Ok(());
    };
    let mut ms = Vec::with_capacity(repeat as usize);
    for _ in 0..repeat {
        let t = std::time::Instant::now();
        run()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    let q = |p: f64| cpml_stats::quantile(&ms, p).unwrap_or(f64::NAN);
    println!(
        "{}",
        serde_json::json!({
            "model": net.spec().to_string(),
            "nodes": logits.len(),
            "runs": ms.len(),
            "latency_ms": { "min": ms[0], "p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": ms[ms.len() - 1] },
        })
    );
    Ok(())
}
