//! `iron chamfer A B`: Chamfer L1 between two meshes (placeholder until the geometry lands).

/// Arguments of `iron chamfer`.
#[derive(clap::Args)]
pub struct ChamferArgs {}

pub fn run(_args: &ChamferArgs) -> anyhow::Result<()> {
    anyhow::bail!("not implemented yet")
}
