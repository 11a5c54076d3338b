//! Training and evaluation of CPML's occupancy models (SPEC §6.2–6.4), as a library the
//! `cpml train` / `cpml eval` commands drive (they add progress bars, files and plots).
//!
//! - [`data`]: a dataset split in memory, feature views (the single-robot ablation), batches.
//! - [`fit`]: the training loop, its settings and report.
//! - [`metrics`]: confusion matrix, P/R/F1, distance accuracy, latency summaries.
//! - [`evaluate`]: test metrics of a model and the baselines that need no training.
//! - [`report`]: `cpml eval`'s engine: runs evaluated (or their stored results reused), seeds
//!   aggregated into rows beside the baselines, the Markdown table.
#![deny(missing_docs)]

pub mod data;
pub mod evaluate;
pub mod fit;
pub mod metrics;
pub mod report;

/// Why training or evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A setting is unusable (names the field).
    #[error("training config: {0}")]
    Config(String),
    /// The dataset is unusable.
    #[error("dataset: {0}")]
    Data(String),
    /// Reading the dataset failed.
    #[error(transparent)]
    Dataset(#[from] dataset::builder::DatasetError),
    /// The model failed.
    #[error(transparent)]
    Model(#[from] gnn::GnnError),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A report is unreadable or does not fit the data it is evaluated on.
    #[error("{0}")]
    Report(String),
    /// The loss became NaN or infinite.
    #[error("training diverged in epoch {epoch} (non-finite loss); lower the learning rate")]
    Diverged {
        /// 1-based.
        epoch: usize,
    },
}
