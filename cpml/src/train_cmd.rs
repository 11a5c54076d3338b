//! `cpml train` and `cpml eval`: training a model on a dataset (SPEC §6.2) with progress
//! bars, report and plots, and evaluating trained runs against the baselines on the test
//! split (SPEC §6.4) as a table and a figure.

use std::path::{Path, PathBuf};

use anyhow::Context;
use dataset::protocol::Split;
use indicatif::{ProgressBar, ProgressStyle};
use trainer::data::{load_split, FeatureView, SplitData};
use trainer::fit::{train, Progress, TrainConfig};
use trainer::report::{evaluate_runs, markdown, read_report, write_json, EvalSpec, MODEL_FILE, REPORT_FILE};

use crate::infer_cmd::ModelArgs;

/// Feature views on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ViewArg {
    /// All features.
    Full,
    /// Collaborative features merged / zeroed (the single-robot ablation).
    SingleRobot,
}

impl From<ViewArg> for FeatureView {
    fn from(v: ViewArg) -> Self {
        match v {
            ViewArg::Full => FeatureView::Full,
            ViewArg::SingleRobot => FeatureView::SingleRobot,
        }
    }
}

/// Arguments of `cpml train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Dataset directory (from `cpml dataset build`; its window must match --window).
    #[arg(long, env = "CPML_TRAIN_DATA")]
    data: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
    /// Output directory: model.safetensors, report.json, loss.png, confusion.png, pr.png.
    #[arg(long)]
    out: PathBuf,
    /// Seed of initialisation, shuffling and dropout.
    #[arg(long, default_value_t = 1, env = "CPML_TRAIN_SEED")]
    seed: u64,
    /// Epochs at most.
    #[arg(long, default_value_t = 200)]
    epochs: usize,
    /// Early-stopping patience, epochs.
    #[arg(long, default_value_t = 20)]
    patience: usize,
    /// Graphs per optimiser step (SPEC: 8–32).
    #[arg(long, default_value_t = 16)]
    batch_graphs: usize,
    /// Shards a batch is split into, run side by side on the cores with their gradients
    /// added; BatchNorm normalises each shard by its own statistics (1: one pass per batch).
    #[arg(long, default_value_t = 1, env = "CPML_TRAIN_SHARDS")]
    shards: usize,
    /// Extra loss weight of a class's occupied voxels, on top of pos_weight: CLASS=WEIGHT
    /// with CLASS one of workstation, robot, boundary, klt (e.g. robot=4); repeat per class.
    #[arg(long = "class-weight", value_name = "CLASS=WEIGHT", value_parser = parse_class_weight)]
    class_weights: Vec<(String, f64)>,
    /// Training graphs per epoch, drawn afresh each epoch (default: the whole split).
    #[arg(long)]
    epoch_graphs: Option<usize>,
    /// Peak learning rate (default: 1e-3, ECC 5e-4).
    #[arg(long)]
    lr: Option<f64>,
    /// First cosine cycle, epochs (each following one twice as long).
    #[arg(long, default_value_t = 10)]
    restart_epochs: usize,
    /// Which features the model sees.
    #[arg(long, value_enum, default_value_t = ViewArg::Full)]
    view: ViewArg,
    /// Validation graphs per epoch, evenly spaced (default: the whole split; the kept model
    /// is always scored on all of it).
    #[arg(long)]
    val_graphs: Option<usize>,
}

impl TrainArgs {
    /// Shards a batch is split into.
    pub fn shards(&self) -> usize {
        self.shards
    }
}

fn parse_class_weight(arg: &str) -> Result<(String, f64), String> {
    let (class, weight) = arg.split_once('=').ok_or("expected CLASS=WEIGHT, e.g. robot=4")?;
    let weight = weight.trim().parse().map_err(|e| format!("the weight of {class}: {e}"))?;
    Ok((class.trim().to_owned(), weight))
}

/// A line above the bar, or on stderr when the bar is hidden (not a terminal).
fn println_above(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

fn load(dir: &Path, split: Split, view: FeatureView) -> anyhow::Result<SplitData> {
    load_split(dir, split, view).with_context(|| format!("loading the {split:?} split of {}", dir.display()))
}

pub fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    let spec = args.model.spec()?;
    let view = FeatureView::from(args.view);
    let mut config = TrainConfig::defaults(spec, view, args.seed);
    config.max_epochs = args.epochs;
    config.patience = args.patience;
    config.batch_graphs = args.batch_graphs;
    config.shards = args.shards;
    for (class, weight) in &args.class_weights {
        if config.class_weights.insert(class.clone(), *weight).is_some() {
            anyhow::bail!("--class-weight {class} is given twice");
        }
    }
    config.epoch_graphs = args.epoch_graphs;
    config.restart_epochs = args.restart_epochs;
    config.val_graphs = args.val_graphs;
    if let Some(lr) = args.lr {
        config.lr = lr;
        config.min_lr = config.min_lr.min(lr);
    }
    config.validate()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let train_data = load(&args.data, Split::Train, view)?;
    let val_data = load(&args.data, Split::Validation, view)?;
    eprintln!(
        "training {spec} ({view:?} features, seed {}) on {} graphs, validating on {}; pos_weight {:.3}",
        args.seed,
        train_data.samples.len(),
        val_data.samples.len(),
        train_data.manifest.pos_weight
    );
    if let Some(sizes) = trainer::data::neighbourhood_sizes(&val_data.samples, spec.edges) {
        eprintln!("{}, validation graphs: {sizes}", spec.edges);
    }
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("epoch {prefix} {bar:30} {pos}/{len} steps loss {msg} [{elapsed} / {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut running = 0.0;
    let model_path = args.out.join(MODEL_FILE);
    let trained = train(&config, &train_data, &val_data, &model_path, |p| match p {
        Progress::EpochStart { epoch, steps } => {
            bar.reset();
            bar.set_length(steps as u64);
            bar.set_prefix(epoch.to_string());
            running = f64::NAN;
        }
        Progress::Step(loss) => {
            running = if running.is_nan() { loss } else { 0.95 * running + 0.05 * loss };
            bar.set_message(format!("{running:.4}"));
            bar.inc(1);
        }
        Progress::Epoch(e) => println_above(
            &bar,
            format!(
                "epoch {:>3}  lr {:.2e}  train {:.4}  val {:.4}  val F1 {:.3}{}  ({:.1} s)",
                e.epoch,
                e.lr,
                e.train_loss,
                e.val_loss,
                e.val_f1,
                if e.improved { "  ✓ saved" } else { "" },
                e.train_seconds
            ),
        ),
    });
    let mut report =
        trained.with_context(|| format!("training on {} (--window {})", args.data.display(), spec.window))?;
    bar.finish_and_clear();
    report.data = args.data.display().to_string();
    let path = args.out.join(REPORT_FILE);
    write_json(&path, &report)?;
    let plots = cpml_plots::training_plots(&args.out, &report)?;
    let v = &report.validation;
    println!(
        "best epoch {} of {}: validation loss {:.4}; at threshold {:.2}: F1 {:.3} (P {:.3}, R {:.3}); {} parameters; {:.0} s",
        report.best_epoch,
        report.history.len(),
        report.best_val_loss,
        report.threshold,
        v.f1,
        v.precision,
        v.recall,
        report.parameters,
        report.seconds
    );
    println!("wrote {}, {}, {}", model_path.display(), path.display(), plots.join(", "));
    Ok(())
}

/// Arguments of `cpml replot`.
#[derive(Debug, clap::Args)]
pub struct ReplotArgs {
    /// A training run's directory (with report.json).
    run: PathBuf,
}

/// Redraws a run's plots from its report.
pub fn run_replot(args: ReplotArgs) -> anyhow::Result<()> {
    let report = read_report(&args.run)?;
    println!("wrote {}", cpml_plots::training_plots(&args.run, &report)?.join(", "));
    Ok(())
}

/// Arguments of `cpml eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Training run directories (each with report.json and model.safetensors).
    #[arg(long = "run", required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Output directory: eval.json, eval.md, eval-f1.png.
    #[arg(long)]
    out: PathBuf,
    /// Graphs timed one by one for the inference latency.
    #[arg(long, default_value_t = 200)]
    latency_graphs: usize,
    /// Dataset directories to evaluate on, one per window (default: the directory each
    /// report names). A run must have been trained on the same protocol build: its report's
    /// training-graph count and pos_weight are checked against the dataset's manifest.
    #[arg(long = "data", num_args = 1..)]
    data: Vec<PathBuf>,
}

pub fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let spec = EvalSpec { runs: args.runs, data: args.data, latency_graphs: args.latency_graphs };
    let report = evaluate_runs(&spec, &mut |line| eprintln!("{line}"))?;
    let json = args.out.join("eval.json");
    write_json(&json, &report)?;
    let md = args.out.join("eval.md");
    std::fs::write(&md, markdown(&report)).with_context(|| format!("writing {}", md.display()))?;
    let png = cpml_plots::eval_plot(&args.out.join("eval-f1.png"), &report.rows)?;
    print!("{}", markdown(&report));
    println!("wrote {}, {}, {png}", json.display(), md.display());
    Ok(())
}
