use anyhow::Result; pub(super) fn run(p: &std::path::Path) -> Result<super::FixtureReport> { anyhow::bail!("{}: depth parity not built yet", p.display()) }
