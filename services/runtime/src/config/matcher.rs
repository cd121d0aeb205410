//! The `[matcher]` section.

use super::*;

/// `[matcher]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct MatcherSection {
    /// Run the matcher stage.
    #[serde(default = "d_true")]
    pub enabled: bool,
    /// A frame older than this when the matcher gets to it is shed, ms.
    #[serde(default = "d_budget")]
    pub budget_ms: f64,
    /// Worker threads of the docking search.
    #[serde(default = "d_threads")]
    pub threads: u32,
    /// Search automatically. `false`: the matcher only refines poses an operator gives (§7), so
    /// every part is first located by a person — for part types the search cannot find yet.
    #[serde(default = "d_true")]
    pub automatic: bool,
}
impl Default for MatcherSection {
    fn default() -> Self {
        Self {
            enabled: true,
            budget_ms: d_budget(),
            threads: d_threads(),
            automatic: true,
        }
    }
}
