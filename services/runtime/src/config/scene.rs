//! The `[scene]` section: the simulated mixed bin.

use super::*;

/// One part type and count of the simulated bin.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct PartCount {
    /// Part type (a settings file in the parts folder).
    pub name: String,
    /// Instances.
    pub count: u32,
}

/// `[scene]`: the simulated mixed bin.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct SceneSection {
    /// Seed of the bin.
    #[serde(default = "d_seed")]
    pub seed: u64,
    /// `piled` or `separated`.
    #[serde(default = "d_layout")]
    pub layout: Layout,
    /// Parts in the bin.
    #[serde(default)]
    pub parts: Vec<PartCount>,
}
fn d_seed() -> u64 {
    1
}
fn d_layout() -> Layout {
    Layout::Piled
}
