//! `cpml layout NAME`: a layout's TOML on stdout, checked — the shipped ones, a generated one
//! (`generated:SEED`) to save and edit, or a file to validate.

/// Arguments of `cpml layout`.
#[derive(Debug, clap::Args)]
pub struct LayoutArgs {
    /// layout1, layout2, layout3, generated:SEED or a layout TOML file.
    #[arg(value_name = "LAYOUT")]
    layout: String,
}

/// Prints the layout's TOML.
pub fn run(args: LayoutArgs) -> anyhow::Result<()> {
    print!("{}", cpml_world::Layout::toml(&args.layout)?);
    Ok(())
}
