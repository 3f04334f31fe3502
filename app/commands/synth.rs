//! `uniworld synth`: write synthetic scenes to disk (and optionally a contact sheet per scene).

use anyhow::{Context, Result};
use std::path::PathBuf;
use uniworld_model::world::{self, io};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1)]
    pub count: u64,
    #[arg(long)]
    pub out: PathBuf,
    /// Also write SCENE/contact_sheet.png (frames, depth, BEV).
    #[arg(long)]
    pub sheet: bool,
}

pub fn run(a: Args) -> Result<()> {
    let end =
        a.seed.checked_add(a.count).with_context(|| format!("--seed {} --count {}: the seeds run past {}", a.seed, a.count, u64::MAX))?;
    if a.count == 0 {
        anyhow::bail!("--count 0: nothing to write");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    for s in a.seed..end {
        let scene = world::generate(s);
        let dir = a.out.join(&scene.meta.name);
        io::write_scene(&scene, &dir)?;
        if a.sheet {
            let p = dir.join("contact_sheet.png");
            world::sheet::contact_sheet(&scene).save(&p).with_context(|| format!("writing {}", p.display()))?;
        }
        crate::output::print(
            &(format!(
                "{}  maneuver {:?}  command {}  agents {}",
                dir.display(),
                scene.meta.maneuver,
                scene.meta.ego_status.driving_command.name(),
                scene.meta.agents.len()
            ) + "\n"),
        )?;
    }
    Ok(())
}
