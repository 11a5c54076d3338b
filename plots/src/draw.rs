//! Drawing one PNG: the embedded font, the white canvas, errors that name the file, and the
//! series colours.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// A picture that could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("drawing {}: {message}", path.display())]
pub struct PlotError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

pub(crate) type PlotResult = Result<(), Box<dyn std::error::Error>>;
pub(crate) type Panel<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Registers the embedded font once (plotters draws text with it).
fn ensure_font() -> Result<(), String> {
    let mut font_error = None;
    REGISTER.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_err() {
            font_error = Some("the embedded font did not load".to_owned());
        }
    });
    font_error.map_or(Ok(()), Err)
}

/// Draws one PNG of `size` at `path` on a white background with `f`; the path as text.
pub(crate) fn draw_png(
    path: &Path,
    size: (u32, u32),
    f: impl FnOnce(&Panel<'_>) -> PlotResult,
) -> Result<String, PlotError> {
    let failed = |message: String| PlotError { path: path.to_owned(), message };
    ensure_font().map_err(failed)?;
    let run = || -> PlotResult {
        let root = BitMapBackend::new(path, size).into_drawing_area();
        root.fill(&WHITE)?;
        f(&root)?;
        root.present()?;
        Ok(())
    };
    run().map_err(|e| failed(e.to_string()))?;
    Ok(path.display().to_string())
}

/// The colours of series, in order (matplotlib's tab10).
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];
