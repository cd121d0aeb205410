//! The `[stages]` section: replacements of the built-in stage processes.

use super::*;

/// A stage's executable, to replace the built-in one (e.g. another planner).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StageCommand {
    /// Program and arguments; the supervisor appends `--config FILE --cell NAME`.
    pub command: Vec<String>,
}

/// `[stages]`: optional replacements of the built-in stage processes.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StagesSection {
    /// Ingest stage command.
    #[serde(default)]
    pub ingest: Option<StageCommand>,
    /// Matcher stage command.
    #[serde(default)]
    pub matcher: Option<StageCommand>,
    /// Gate stage command.
    #[serde(default)]
    pub gate: Option<StageCommand>,
    /// Planner stage command.
    #[serde(default)]
    pub planner: Option<StageCommand>,
    /// Arm stage command.
    #[serde(default)]
    pub arm: Option<StageCommand>,
}
