//! `cpml infer`: one graph through a model file, logits out as JSON (for checking PyG-trained
//! weights, scripting, and debugging a model outside the server).

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{Device, Tensor};

use gnn::gatv2::{Gatv2Config, Gatv2Net, Pass};

/// The model architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Arch {
    /// Standard GATv2 (SPEC §6.1).
    StandardGatv2,
    /// Complex GATv2.
    ComplexGatv2,
    /// Edge-conditioned convolution.
    Ecc,
}

/// Arguments of `cpml infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    /// Architecture of the model file.
    #[arg(long, value_enum)]
    arch: Arch,
    /// Temporal window the model was trained for: 1 (16 features) or 3 / 5 (17 features).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(["1", "3", "5"]))]
    window: String,
    /// Model weights (.safetensors, names as in docs/models.md).
    #[arg(long)]
    model: PathBuf,
    /// The graph: `{"x": [[f0, f1, ...], ...]}`, one row of SPEC §5.5 features per node
    /// (complete graph implied).
    #[arg(long)]
    graph: PathBuf,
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
    let features = if args.window == "1" { 16 } else { 17 };
    let config = match args.arch {
        Arch::StandardGatv2 => Gatv2Config::standard(features),
        Arch::ComplexGatv2 => Gatv2Config::complex(features),
        Arch::Ecc => anyhow::bail!("--arch ecc: the ECC model is not implemented yet (docs/models.md)"),
    };
    let x = read_graph(&args.graph)?;
    // the graph first: a T3 graph given to a T1 model is the graph's problem, not the file's
    gnn::check_features(&x, features)
        .with_context(|| format!("{} (--window {})", args.graph.display(), args.window))?;
    let net = Gatv2Net::load(config, &args.model, &Device::Cpu)?;
    let logits = net.forward(&x, Pass::Eval).with_context(|| format!("{}", args.graph.display()))?;
    println!("{}", serde_json::json!({ "logits": logits.to_vec1::<f32>()? }));
    Ok(())
}
