//! The `[order]` section: the default order and where delivered parts go.

use super::*;

/// One line of an order.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OrderItem {
    /// Part type.
    pub part: String,
    /// How many.
    pub count: u32,
    /// Required placement accuracy, mm.
    #[serde(default = "d_acc")]
    pub accuracy_mm: f64,
    /// Required placement accuracy about the vertical, degrees.
    #[serde(default = "d_acc")]
    pub accuracy_deg: f64,
}
fn d_acc() -> f64 {
    2.0
}

/// `[order]`: the default order, and where delivered parts go.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OrderSection {
    /// Items, delivered in this sequence.
    #[serde(default)]
    pub items: Vec<OrderItem>,
    /// Destination of the first part delivered (base frame, on the destination table), mm.
    #[serde(default = "d_dest")]
    pub destination_mm: [f64; 3],
    /// Step from one destination to the next, mm.
    #[serde(default = "d_pitch")]
    pub destination_pitch_mm: [f64; 3],
    /// Direction of the destination's X axis (the pinch axis at release) about the vertical, deg.
    #[serde(default)]
    pub destination_yaw_deg: f64,
    /// Captures per part (each a cycle: a look at a fresh pile or a retake) before the item is
    /// given up.
    #[serde(default = "d_attempts")]
    pub max_attempts: u32,
    /// A match the gate refuses re-piles the bin this many times (per part) before a person is
    /// asked: a person's time for the cell's.
    #[serde(default = "d_repile_first")]
    pub repile_before_asking: u32,
    /// A match the gate refuses is captured again this many times (per pile) before the bin
    /// is re-piled or a person asked: a second look with its own sensor noise costs a capture,
    /// a re-pile costs a randomize motion.
    #[serde(default = "d_retakes")]
    pub retakes_before_repile: u32,
}
fn d_retakes() -> u32 {
    1
}
fn d_repile_first() -> u32 {
    2
}
fn d_dest() -> [f64; 3] {
    [450.0, -300.0, 0.0]
}
fn d_pitch() -> [f64; 3] {
    [0.0, 60.0, 0.0]
}
fn d_attempts() -> u32 {
    16
}
impl Default for OrderSection {
    fn default() -> Self {
        Self {
            items: Vec::new(),
            destination_mm: d_dest(),
            destination_pitch_mm: d_pitch(),
            destination_yaw_deg: 0.0,
            max_attempts: d_attempts(),
            repile_before_asking: d_repile_first(),
            retakes_before_repile: d_retakes(),
        }
    }
}

impl OrderSection {
    /// The part of the first item ("" for an empty order); stream mode looks for it.
    pub fn first_part(&self) -> &str {
        self.items.first().map_or("", |i| i.part.as_str())
    }

    /// The part types of the items, each once, in order (what a stage prepares before it says
    /// it is up).
    pub fn part_types(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for i in &self.items {
            if !out.contains(&i.part) {
                out.push(i.part.clone());
            }
        }
        out
    }
}
