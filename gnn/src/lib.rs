//! CPML's graph neural networks in candle (SPEC §6; issue 4, in progress).
//!
//! - [`attention`]: the fused GATv2 attention kernel for complete voxel graphs (a candle
//!   `CustomOp3` with its own backward).
//! - [`neighbourhood`]: k-nearest-neighbour graphs (CSR) and the fused GATv2 attention over
//!   them, O(N·k) per layer instead of O(N²).
//! - [`gatv2`]: the Standard and Complex GATv2 networks with PyTorch Geometric's parameter
//!   names, loadable from `.safetensors`.
//! - [`edge_conv`]: the fused ECC message step (no per-edge weight matrices).
//! - [`ecc`]: the ECC network with PyG `NNConv` names.
//! - [`model`]: one interface over the three (`Arch`, `ModelSpec`, `Model`).
//! - [`loss`]: stable BCE on logits with a positive-class weight.
#![deny(missing_docs)]

pub mod attention;
pub mod ecc;
pub mod edge_conv;
pub mod gatv2;
mod kernels;
pub mod layers;
pub mod loss;
pub mod model;
pub mod neighbourhood;

pub use layers::{training_rng, update_running_statistics, NormStatistics, Pass};
pub use model::{Arch, Model, ModelFileSpec, ModelSpec, UnknownArch};
pub use neighbourhood::Edges;

/// Sets up the process for candle's CPU work; call it at the start of `main`, before other
/// threads exist (it sets an environment variable).
///
/// - **Thread count**, if the user has not set `RAYON_NUM_THREADS`: without it candle counts
///   the physical cores on every matrix product — on Linux by parsing `/proc/cpuinfo` — which
///   was a fifth of a 100-node forward pass here, and on a 2-vCPU machine it settles on one
///   thread. This sets it to the available parallelism.
/// - **Freed memory stays in the process** (glibc): a training step allocates and frees tens of
///   MB of tensors, and by default glibc hands large blocks back to the kernel, so every step
///   page-faulted them in again (12 % of a Standard GATv2 T3 training step). Blocks up to
///   256 MiB now come from the heap, and up to 1 GiB of free heap is kept.
pub fn tune_process() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator settings; it is called before other threads run.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// Sets up a process that trains with shards side by side (`cpml train --shards`); call it
/// after [`tune_process`], before other threads exist. candle runs its element-wise ops on a
/// spin-barrier pool of its own (`CANDLE_NUM_THREADS`, else `RAYON_NUM_THREADS` threads) that
/// one caller uses at a time: shards on every core queued for it and spun, and two shards ran
/// 1.7× slower than one pass. This gives that pool one thread (no helper, no spinning) unless
/// the user set `CANDLE_NUM_THREADS`.
pub fn tune_process_for_shards() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum GnnError {
    /// A model file is unreadable, or lacks or misshapes a tensor.
    #[error("model {path}: {message}")]
    Model {
        /// The file.
        path: String,
        /// What was wrong (names the tensor).
        message: String,
    },
    /// The input graph is unusable.
    #[error("graph: {0}")]
    Input(String),
    /// A model spec is not one that exists (a window, graph option or variant the
    /// architecture does not have).
    #[error("model spec: {0}")]
    Spec(String),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Tensor(String),
}

impl GnnError {
    fn candle(e: candle_core::Error) -> GnnError {
        GnnError::Tensor(e.to_string())
    }
}

/// Checks node features `x [N, F]`: two dimensions, `F == width`, N ≥ 1, every value finite.
pub fn check_features(x: &candle_core::Tensor, width: usize) -> Result<(), GnnError> {
    let (n, f) = x
        .dims2()
        .map_err(|_| GnnError::Input(format!("features of shape {:?}; expected [nodes, {width}]", x.dims())))?;
    if n == 0 {
        return Err(GnnError::Input("no nodes: an empty graph has nothing to classify".into()));
    }
    if f != width {
        return Err(GnnError::Input(format!("nodes have {f} features; this model takes {width} features")));
    }
    let values = x
        .to_dtype(candle_core::DType::F32)
        .and_then(|t| t.flatten_all()?.to_vec1::<f32>())
        .map_err(GnnError::candle)?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(GnnError::Input(format!("node {} feature {} is {}", i / f, i % f, values[i])));
    }
    Ok(())
}
