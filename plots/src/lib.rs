//! CPML's pictures (PNG, plotters), drawn from report types, never from commands: a fused
//! frame, a map's 2-D grid, the sweep's figures, a training run's curves, the evaluation's F1 chart. The font
//! is compiled in (DejaVu Sans, see `assets/DejaVuSans.LICENSE`), so rendering needs nothing
//! from the machine.
#![deny(missing_docs)]

mod draw;
mod frames;
mod models;
mod sweep;

pub use draw::PlotError;
pub use frames::{fused_frame_png, grid_png};
pub use models::{eval_plot, training_plots};
pub use sweep::sweep_plots;
