//! The service catalogue: every service of a cell, in one place.
//!
//! A service's full iceoryx2 name is `pickcell/<cell>/<name>`, where `<cell>` is the cell's name
//! prefix (so parallel cells and tests never share a service). Sizing here is what the
//! publisher preallocates; `docs/services.md` turns it into bytes.

/// iceoryx2 messaging pattern of a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    /// Publish-subscribe.
    PublishSubscribe,
    /// Request-response.
    RequestResponse,
}

/// One service of the cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSpec {
    /// Name below the cell prefix.
    pub name: &'static str,
    /// Messaging pattern.
    pub pattern: Pattern,
    /// iceoryx2 type name of the payload (request type for request-response).
    pub payload: &'static str,
    /// iceoryx2 type name of the user header (`"()"` for none) or of the response.
    pub header_or_response: &'static str,
    /// Maximum publishers (clients for request-response).
    pub max_publishers: usize,
    /// Maximum subscribers (servers for request-response), including spares for probes.
    pub max_subscribers: usize,
    /// Samples each subscriber may have queued.
    pub subscriber_buffer: usize,
    /// Samples each subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Samples a late subscriber receives on connect.
    pub history: usize,
    /// Samples a publisher may have loaned at once.
    pub publisher_loans: usize,
    /// Maximum nodes that may open the service.
    pub max_nodes: usize,
}

impl ServiceSpec {
    /// Samples the publisher preallocates (iceoryx2's formula:
    /// subscribers × (buffer + borrowed) + history + loans).
    pub const fn preallocated_samples(&self) -> usize {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_borrowed)
            + self.history
            + self.publisher_loans
    }
}

const fn pubsub(
    name: &'static str,
    payload: &'static str,
    max_publishers: usize,
    max_subscribers: usize,
    subscriber_buffer: usize,
) -> ServiceSpec {
    ServiceSpec {
        name,
        pattern: Pattern::PublishSubscribe,
        payload,
        header_or_response: "()",
        max_publishers,
        max_subscribers,
        subscriber_buffer,
        subscriber_borrowed: 2,
        history: 0,
        publisher_loans: 2,
        max_nodes: 16,
    }
}

/// Organised point clouds, `[PointXyz]` with a `CloudHeader`. Each subscriber may queue one
/// frame and hold one: a stage works on the newest frame and sheds older ones, so a deep queue
/// would only waste shared memory (a full-size frame is 15 MiB). Four consumers (matcher, gate,
/// planner, supervisor), two for a planner swap (the new planner in shadow and the old one
/// finishing its cycles), plus two spare slots for a probe and an external client.
pub const CLOUD: ServiceSpec = ServiceSpec {
    name: "cloud",
    pattern: Pattern::PublishSubscribe,
    payload: "pickcell::PointXyz",
    header_or_response: "pickcell::CloudHeader",
    max_publishers: 1,
    max_subscribers: 8,
    subscriber_buffer: 1,
    subscriber_borrowed: 1,
    history: 0,
    publisher_loans: 1,
    max_nodes: 12,
};

/// Capture requests, supervisor → ingest (order mode).
pub const CAPTURE_TRIGGER: ServiceSpec =
    pubsub("capture-trigger", "pickcell::CaptureTrigger", 2, 4, 4);
/// Matcher output.
pub const DETECTIONS: ServiceSpec = pubsub("detections", "pickcell::DetectionSet", 2, 6, 4);
/// Gate output.
pub const VERDICTS: ServiceSpec = pubsub("verdicts", "pickcell::Verdict", 2, 8, 8);
/// Planner output; three publishers: the active planner, a new one in shadow, and an old one
/// still exiting after a swap.
pub const PLANS: ServiceSpec = pubsub("plans", "pickcell::Plan", 3, 6, 4);
/// Releases, supervisor → arm.
pub const RELEASES: ServiceSpec = pubsub("releases", "pickcell::Release", 1, 4, 4);
/// Arm commands, supervisor → arm.
pub const ARM_COMMANDS: ServiceSpec = pubsub("arm-commands", "pickcell::ArmCommand", 1, 4, 4);
/// Arm status from the control loop.
pub const ARM_STATUS: ServiceSpec = pubsub("arm-status", "pickcell::ArmStatus", 1, 6, 8);
/// Pick outcomes.
pub const PICK_OUTCOMES: ServiceSpec = pubsub("pick-outcomes", "pickcell::PickOutcome", 1, 4, 8);
/// Heartbeats of every stage.
pub const HEARTBEAT: ServiceSpec = pubsub("heartbeat", "pickcell::Heartbeat", 12, 4, 32);
/// Cycle reports, supervisor → probes and journal.
/// The last 32 are kept for a probe that attaches late.
pub const CYCLE_REPORTS: ServiceSpec = ServiceSpec {
    history: 32,
    ..pubsub("cycle-reports", "pickcell::CycleReport", 1, 6, 32)
};
/// Human intervention requests; the last 4 are kept for an operator station that attaches
/// while a request is open.
pub const INTERVENTION_REQUESTS: ServiceSpec = ServiceSpec {
    history: 4,
    ..pubsub(
        "intervention-requests",
        "pickcell::InterventionRequest",
        1,
        4,
        4,
    )
};
/// Human intervention answers.
pub const INTERVENTION_ANSWERS: ServiceSpec = pubsub(
    "intervention-answers",
    "pickcell::InterventionAnswer",
    4,
    2,
    4,
);
/// Poses to refine instead of searching (operator answers), supervisor → matcher.
pub const POSE_HINTS: ServiceSpec = pubsub("pose-hints", "pickcell::PoseHint", 1, 4, 4);
/// Control of the running daemon (request-response).
pub const CONTROL: ServiceSpec = ServiceSpec {
    name: "control",
    pattern: Pattern::RequestResponse,
    payload: "pickcell::ControlRequest",
    header_or_response: "pickcell::ControlResponse",
    max_publishers: 4,
    max_subscribers: 1,
    subscriber_buffer: 2,
    subscriber_borrowed: 2,
    history: 0,
    publisher_loans: 2,
    max_nodes: 8,
};

/// Every service of a cell.
pub const ALL: &[ServiceSpec] = &[
    CLOUD,
    CAPTURE_TRIGGER,
    DETECTIONS,
    VERDICTS,
    PLANS,
    RELEASES,
    ARM_COMMANDS,
    ARM_STATUS,
    PICK_OUTCOMES,
    HEARTBEAT,
    CYCLE_REPORTS,
    INTERVENTION_REQUESTS,
    INTERVENTION_ANSWERS,
    POSE_HINTS,
    CONTROL,
];

/// The full iceoryx2 service name of `spec` in cell `cell`.
pub fn service_name(cell: &str, spec: &ServiceSpec) -> String {
    format!("pickcell/{cell}/{}", spec.name)
}
