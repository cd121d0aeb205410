//! What every pickcell process repeats, kept small: the cell (its iceoryx2 configuration with a
//! per-cell prefix), node creation, services opened from the catalogue, heartbeats,
//! CLOCK_MONOTONIC stamps, shutdown on SIGTERM/SIGINT, config loading and tracing setup.
//!
//! Shutdown: iceoryx2 nodes are created with `SignalHandlingMode::HandleTerminationRequests`, so
//! SIGTERM and SIGINT set a flag that [`Cell::keep_running`] (through `Node::wait`) reports; a
//! stage's loop ends, its ports and node drop, and its shared memory is released.

pub mod config;
pub mod figure;
pub mod layout;
pub mod stage;

use core::fmt::Debug;
use core::time::Duration;
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use shared_types::catalogue::{self, ServiceSpec};
use shared_types::{CloudHeader, Heartbeat, Name32, PointXyz};
use std::path::Path;

pub use config::{CellConfig, ConfigLoadError};
pub use hw::clock::monotonic_ns;

/// The iceoryx2 service type every process of a cell uses.
pub type Ipc = ipc::Service;
/// A publish-subscribe service of the cell.
pub type PubSub<T> = PortFactory<Ipc, T, ()>;
/// The cloud service.
pub type CloudService = PortFactory<Ipc, [PointXyz], CloudHeader>;
/// The daemon's control service.
pub type ControlService = iceoryx2::service::port_factory::request_response::PortFactory<
    Ipc,
    shared_types::ControlRequest,
    (),
    shared_types::ControlResponse,
    (),
>;
/// A client of the daemon's control service.
pub type ControlClient = iceoryx2::port::client::Client<
    Ipc,
    shared_types::ControlRequest,
    (),
    shared_types::ControlResponse,
    (),
>;
/// The daemon's side of the control service.
pub type ControlServer = iceoryx2::port::server::Server<
    Ipc,
    shared_types::ControlRequest,
    (),
    shared_types::ControlResponse,
    (),
>;
/// A node of the cell's iceoryx2 service type.
pub type CellNode = iceoryx2::node::Node<Ipc>;
/// A subscriber of the cloud service.
pub type CloudSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, [PointXyz], CloudHeader>;
/// A received cloud sample (read in place in shared memory).
pub type CloudSample = iceoryx2::sample::Sample<Ipc, [PointXyz], CloudHeader>;

/// The frame a downstream stage (gate, planner) holds while it waits for the results of the
/// stages before it: it takes the next frame only when a result for a newer cycle arrives, so
/// in order mode (one frame per cycle) it always has the frame those results came from. A cloud
/// subscriber may hold one sample, so taking the next drops the held one first.
#[derive(Default)]
pub struct HeldCloud {
    sample: Option<CloudSample>,
}

impl HeldCloud {
    /// The held frame if it belongs to `cycle`, after taking newer frames from `sub` while the
    /// held one is older. `None`: the frame of that cycle is gone (a newer one replaced it in
    /// the subscriber's one-frame queue) or never came.
    pub fn for_cycle(&mut self, sub: &CloudSubscriber, cycle: u64) -> Option<&CloudSample> {
        loop {
            let behind = self
                .sample
                .as_ref()
                .is_none_or(|s| s.user_header().cycle_id < cycle);
            if !behind {
                break;
            }
            self.sample = None;
            match sub.receive() {
                Ok(Some(s)) => self.sample = Some(s),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "cloud not received");
                    break;
                }
            }
        }
        self.sample
            .as_ref()
            .filter(|s| s.user_header().cycle_id == cycle)
    }
}

/// Errors opening a cell's node or services.
#[derive(Debug, thiserror::Error)]
pub enum CellOpenError {
    /// The iceoryx2 config file could not be read.
    #[error("cannot read iceoryx2 config {path}: {message}")]
    Config {
        /// File.
        path: String,
        /// Cause.
        message: String,
    },
    /// A name is not valid for iceoryx2.
    #[error("invalid name '{name}': {message}")]
    Name {
        /// The name.
        name: String,
        /// Cause.
        message: String,
    },
    /// The node could not be created.
    #[error("cannot create iceoryx2 node '{node}': {message}")]
    Node {
        /// Node name.
        node: String,
        /// Cause.
        message: String,
    },
    /// A service could not be opened or created (often: another cell with the same name and
    /// different sizing is running, or a different payload type).
    #[error("cannot open service '{service}': {message}")]
    Service {
        /// Full service name.
        service: String,
        /// Cause.
        message: String,
    },
    /// A port (publisher/subscriber) could not be created.
    #[error("cannot create a port on '{service}': {message}; the service may have no free slot")]
    Port {
        /// Full service name.
        service: String,
        /// Cause.
        message: String,
    },
}

/// A cell: its name and the iceoryx2 configuration its processes share.
#[derive(Debug, Clone)]
pub struct Cell {
    name: String,
    iox: iceoryx2::config::Config,
}

/// Why a cell name is refused, or `None` for a good one: 1 to 32 characters of a-z, A-Z, 0-9 and
/// '-'. No '_': it ends the cell's prefix in /dev/shm, so with it one cell's prefix could be the
/// start of another's (`a` and `a_b`) and one cell's cleanup could remove the other's files.
pub fn cell_name_problem(name: &str) -> Option<String> {
    let ok = !name.is_empty()
        && name.len() <= 32
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-');
    (!ok).then(|| {
        format!(
            "a cell name has 1 to 32 characters of a-z, A-Z, 0-9 and '-' (got {} characters{}); no '_': it separates the cell prefix in /dev/shm",
            name.chars().count(),
            if name.contains('_') { ", with '_'" } else { "" }
        )
    })
}

/// The iceoryx2 file prefix of cell `name`.
pub fn cell_prefix(name: &str) -> String {
    format!("iox2_pc_{name}_")
}

impl Cell {
    /// The cell `name`, with `config/iceoryx2.toml` from the working directory if present.
    pub fn new(name: &str) -> Result<Cell, CellOpenError> {
        // Every way a name enters (config, --cell, clients, tests) comes through here.
        if let Some(message) = cell_name_problem(name) {
            return Err(CellOpenError::Name {
                name: name.to_string(),
                message,
            });
        }
        let file = Path::new("config/iceoryx2.toml");
        let mut iox = if file.exists() {
            let path = FilePath::new(file.to_string_lossy().as_bytes()).map_err(|e| {
                CellOpenError::Config {
                    path: file.display().to_string(),
                    message: format!("{e:?}"),
                }
            })?;
            iceoryx2::config::Config::from_file(&path).map_err(|e| CellOpenError::Config {
                path: file.display().to_string(),
                message: format!("{e:?}"),
            })?
        } else {
            iceoryx2::config::Config::default()
        };
        let prefix = cell_prefix(name);
        iox.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| CellOpenError::Name {
            name: prefix.clone(),
            message: format!("{e:?}"),
        })?;
        Ok(Cell {
            name: name.to_string(),
            iox,
        })
    }

    /// Cell name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The iceoryx2 configuration (with the cell's prefix).
    pub fn iox_config(&self) -> &iceoryx2::config::Config {
        &self.iox
    }

    /// Creates this process's node, named `node`. Creating a node also removes the stale
    /// resources of dead nodes of this cell (iceoryx2's cleanup-on-creation), so a crashed run
    /// does not break the next.
    pub fn node(&self, node: &str) -> Result<Node<Ipc>, CellOpenError> {
        let name = NodeName::new(node).map_err(|e| CellOpenError::Name {
            name: node.to_string(),
            message: format!("{e:?}"),
        })?;
        NodeBuilder::new()
            .name(&name)
            .config(&self.iox)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| CellOpenError::Node {
                node: node.to_string(),
                message: format!("{e:?}"),
            })
    }

    /// Full name of a catalogue service in this cell.
    pub fn service_name(&self, spec: &ServiceSpec) -> String {
        catalogue::service_name(&self.name, spec)
    }

    fn iox_service_name(&self, spec: &ServiceSpec) -> Result<ServiceName, CellOpenError> {
        let n = self.service_name(spec);
        ServiceName::new(&n).map_err(|e| CellOpenError::Name {
            name: n,
            message: format!("{e:?}"),
        })
    }

    /// Opens (or creates) a fixed-size publish-subscribe service of the catalogue.
    pub fn pubsub<T: Debug + ZeroCopySend>(
        &self,
        node: &Node<Ipc>,
        spec: &ServiceSpec,
    ) -> Result<PubSub<T>, CellOpenError> {
        let builder = node
            .service_builder(&self.iox_service_name(spec)?)
            .publish_subscribe::<T>();
        sized(builder, spec)
            .open_or_create()
            .map_err(|e| self.service_error(spec, e))
    }

    fn port_error(&self, spec: &ServiceSpec, e: impl Debug) -> CellOpenError {
        CellOpenError::Port {
            service: self.service_name(spec),
            message: format!("{e:?}"),
        }
    }

    /// A subscriber of the publish-subscribe service `spec`.
    pub fn subscriber<T: Debug + ZeroCopySend>(
        &self,
        node: &Node<Ipc>,
        spec: &ServiceSpec,
    ) -> Result<iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>, CellOpenError> {
        self.pubsub::<T>(node, spec)?
            .subscriber_builder()
            .create()
            .map_err(|e| self.port_error(spec, e))
    }

    /// A publisher of the publish-subscribe service `spec`.
    pub fn publisher<T: Debug + ZeroCopySend>(
        &self,
        node: &Node<Ipc>,
        spec: &ServiceSpec,
    ) -> Result<iceoryx2::port::publisher::Publisher<Ipc, T, ()>, CellOpenError> {
        self.pubsub::<T>(node, spec)?
            .publisher_builder()
            .create()
            .map_err(|e| self.port_error(spec, e))
    }

    /// Opens (or creates) the daemon's control service (request-response).
    pub fn control(&self, node: &Node<Ipc>) -> Result<ControlService, CellOpenError> {
        let spec = &catalogue::CONTROL;
        node.service_builder(&self.iox_service_name(spec)?)
            .request_response::<shared_types::ControlRequest, shared_types::ControlResponse>()
            .max_clients(spec.max_publishers)
            .max_servers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .max_active_requests_per_client(spec.subscriber_buffer)
            .max_response_buffer_size(spec.subscriber_borrowed)
            .open_or_create()
            .map_err(|e| self.service_error(spec, e))
    }

    /// A subscriber of the cloud service.
    pub fn cloud_subscriber(&self, node: &Node<Ipc>) -> Result<CloudSubscriber, CellOpenError> {
        self.cloud(node)?
            .subscriber_builder()
            .create()
            .map_err(|e| self.port_error(&catalogue::CLOUD, e))
    }

    /// Opens (or creates) the cloud service.
    pub fn cloud(&self, node: &Node<Ipc>) -> Result<CloudService, CellOpenError> {
        let spec = &catalogue::CLOUD;
        let builder = node
            .service_builder(&self.iox_service_name(spec)?)
            .publish_subscribe::<[PointXyz]>()
            .user_header::<CloudHeader>();
        sized(builder, spec)
            .open_or_create()
            .map_err(|e| self.service_error(spec, e))
    }

    fn service_error(&self, spec: &ServiceSpec, e: impl Debug) -> CellOpenError {
        CellOpenError::Service {
            service: self.service_name(spec),
            message: format!("{e:?}"),
        }
    }

    /// Removes the shared-memory resources of this cell's dead nodes; returns how many were
    /// cleaned.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.remove_unsized_files(Duration::from_secs(5));
        let mut n = 0;
        let _ = Node::<Ipc>::list(&self.iox, |state| {
            if let NodeState::Dead(view) = state
                && view.try_remove_stale_resources().is_ok()
            {
                n += 1;
            }
            CallbackProgression::Continue
        });
        n
    }

    /// Removes this cell's files in `/dev/shm` that are still empty `min_age` after they were
    /// made. iceoryx2 creates a shared-memory file and sizes it at once; a process killed in
    /// between leaves it empty, and iceoryx2 0.10's open of it (as the stale-node cleanup does)
    /// then waits forever — the next run of the cell hung at start (a SIGKILLed daemon, seen in
    /// `after_a_sigkilled_daemon_the_next_run_starts_and_cleans_up`). Returns the files removed.
    fn remove_unsized_files(&self, min_age: Duration) -> usize {
        let prefix = cell_prefix(&self.name);
        let Ok(rd) = std::fs::read_dir("/dev/shm") else {
            return 0;
        };
        rd.filter_map(|e| e.ok())
            .filter(|e| {
                e.file_name().to_string_lossy().starts_with(&prefix)
                    && e.metadata().is_ok_and(|m| {
                        m.is_file()
                            && m.len() == 0
                            && m.modified()
                                .ok()
                                .and_then(|t| t.elapsed().ok())
                                .is_some_and(|age| age >= min_age)
                    })
            })
            .filter(|e| std::fs::remove_file(e.path()).is_ok())
            .count()
    }

    /// Removes what iceoryx2 keeps per prefix after the last node is gone (its 16-byte node
    /// counter in `/dev/shm`), so a stopped cell leaves nothing behind. Does nothing while any node
    /// of the cell is listed. Returns the files removed.
    pub fn remove_leftovers(&self) -> usize {
        if self.node_count() > 0 {
            return 0;
        }
        let prefix = cell_prefix(&self.name);
        let Ok(rd) = std::fs::read_dir("/dev/shm") else {
            return 0;
        };
        rd.filter_map(|e| e.ok())
            .filter(|e| {
                let f = e.file_name();
                let f = f.to_string_lossy();
                f.starts_with(&prefix) && f.ends_with(".global_mgmt")
            })
            .filter(|e| std::fs::remove_file(e.path()).is_ok())
            .count()
    }

    /// Files of this cell in `/dev/shm` (for checks and tests).
    pub fn shm_files(&self) -> Vec<String> {
        let prefix = cell_prefix(&self.name);
        std::fs::read_dir("/dev/shm")
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|f| f.starts_with(&prefix))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Number of nodes of this cell whose process is alive.
    pub fn alive_nodes(&self) -> usize {
        let mut n = 0;
        let _ = Node::<Ipc>::list(&self.iox, |state| {
            if matches!(state, NodeState::Alive(_)) {
                n += 1;
            }
            CallbackProgression::Continue
        });
        n
    }

    /// Before a cell starts: if no process of the cell is alive, removes everything an earlier
    /// run left behind, including what iceoryx2's dead-node cleanup cannot (a service or node
    /// whose creator was killed half-way through creating it, which would otherwise make the
    /// next open fail with "hangs in creation"). Returns the number of files removed, or the
    /// number of live nodes if the cell is in use (then nothing is touched).
    pub fn reset_stale(&self) -> Result<usize, usize> {
        let alive = self.alive_nodes();
        if alive > 0 {
            return Err(alive);
        }
        self.cleanup_dead_nodes();
        let prefix = cell_prefix(&self.name);
        let root = self.iox.global.root_path().to_string();
        let root = std::path::PathBuf::from(root);
        let mut removed = 0;
        let mut sweep = |dir: &Path| {
            let Ok(rd) = std::fs::read_dir(dir) else {
                return;
            };
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix)
                    && std::fs::remove_file(e.path()).is_ok()
                {
                    removed += 1;
                }
            }
        };
        sweep(Path::new("/dev/shm"));
        sweep(&root.join("services"));
        sweep(&root.join("nodes"));
        if let Ok(rd) = std::fs::read_dir(root.join("nodes")) {
            for e in rd.flatten().filter(|e| e.path().is_dir()) {
                sweep(&e.path());
                // Only removes the node folder if it is now empty.
                let _ = std::fs::remove_dir(e.path());
            }
        }
        Ok(removed)
    }

    /// Names of the live nodes of this cell (for diagnostics).
    pub fn alive_node_names(&self) -> Vec<String> {
        use iceoryx2::node::NodeView;
        let mut v = Vec::new();
        let _ = Node::<Ipc>::list(&self.iox, |state| {
            if let NodeState::Alive(view) = state {
                v.push(
                    view.details()
                        .as_ref()
                        .map_or("?".to_string(), |d| d.name().to_string()),
                );
            }
            CallbackProgression::Continue
        });
        v
    }

    /// Live nodes of the cell's own processes (supervisor and stages), not of the observers that
    /// attach to it (`probe-…`, `station-…`, `ctl-…`).
    pub fn cell_nodes_alive(&self) -> usize {
        self.alive_node_names()
            .iter()
            .filter(|n| {
                !["probe-", "station-", "ctl-"]
                    .iter()
                    .any(|p| n.starts_with(p))
            })
            .count()
    }

    /// Number of nodes of this cell that iceoryx2 still lists (alive or not).
    pub fn node_count(&self) -> usize {
        let mut n = 0;
        let _ = Node::<Ipc>::list(&self.iox, |_| {
            n += 1;
            CallbackProgression::Continue
        });
        n
    }
}

/// Applies the catalogue's sizing to a publish-subscribe service builder.
fn sized<P, H>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, Ipc>,
    spec: &ServiceSpec,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, Ipc>
where
    P: Debug + iceoryx2::prelude::IceoryxSend + ?Sized,
    H: Debug + ZeroCopySend,
{
    b.max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .subscriber_max_buffer_size(spec.subscriber_buffer)
        .subscriber_max_borrowed_samples(spec.subscriber_borrowed)
        .history_size(spec.history)
        .max_nodes(spec.max_nodes)
}

/// Sleeps up to `dt` and says whether the process should go on: false after SIGTERM or SIGINT.
pub fn keep_running(node: &Node<Ipc>, dt: Duration) -> bool {
    !matches!(
        node.wait(dt),
        Err(NodeWaitFailure::TerminationRequest | NodeWaitFailure::Interrupt)
    )
}

/// Publishes this process's heartbeat every `period`.
pub struct Heartbeater {
    publisher: iceoryx2::port::publisher::Publisher<Ipc, Heartbeat, ()>,
    period_ns: u64,
    next_ns: u64,
    beat: Heartbeat,
}

impl Heartbeater {
    /// A heartbeat publisher for stage kind `stage` named `name`.
    pub fn new(
        cell: &Cell,
        node: &Node<Ipc>,
        stage: u32,
        name: &str,
        period: Duration,
    ) -> Result<Heartbeater, CellOpenError> {
        let svc = cell.pubsub::<Heartbeat>(node, &catalogue::HEARTBEAT)?;
        let publisher = svc
            .publisher_builder()
            .create()
            .map_err(|e| CellOpenError::Port {
                service: cell.service_name(&catalogue::HEARTBEAT),
                message: format!("{e:?}"),
            })?;
        Ok(Heartbeater {
            publisher,
            period_ns: period.as_nanos() as u64,
            next_ns: 0,
            beat: Heartbeat {
                stage,
                pid: std::process::id(),
                name: Name32::new(name),
                ..Default::default()
            },
        })
    }

    /// Sends a heartbeat if one is due. A failed send is logged: the supervisor will notice the
    /// silence, which is the right consequence.
    pub fn tick(&mut self, last_cycle_id: u64) {
        let now = monotonic_ns();
        if now < self.next_ns {
            return;
        }
        self.next_ns = now + self.period_ns;
        self.beat.t_ns = now;
        self.beat.last_cycle_id = last_cycle_id;
        if let Err(e) = self.publisher.send_copy(self.beat) {
            tracing::warn!(error = ?e, "heartbeat not sent");
        }
        self.beat.seq += 1;
    }
}

/// The allocator of every pickcell process (each binary's `#[global_allocator]`): mimalloc,
/// not glibc's malloc. The stages allocate and free tens of MiB of per-frame buffers at 10 Hz,
/// and the planner keeps eight frames' voxels and their index, freed out of order. Under glibc
/// (its mmap threshold raised to 32 MiB so that a frame's buffers were not faulted in afresh
/// every frame: 11 700 page faults and ≈ 40 ms of kernel time per frame in `cellbench match`)
/// the planner's heap grew +610 KiB/min over 30 minutes while its allocated bytes stayed flat
/// (heaptrack: 66–76 MB live throughout; the brk heap 89 → 97 MB in two minutes), and a
/// `malloc_trim` every 50 cycles did not stop it. mimalloc's size-segregated pages do not
/// fragment that way, and it keeps a freed page for a second before handing it back, so the
/// next frame finds its buffers mapped (BENCHMARKS.md, Soak).
pub use mimalloc::MiMalloc as CellAllocator;

/// Sets up tracing: human-readable to stderr by default, JSON lines with `json`. The filter is
/// `info` unless `RUST_LOG` says otherwise (a developer convenience, not configuration).
pub fn init_tracing(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
    // iceoryx2 logs to stdout with its own logger; keep it to warnings so our stdout stays ours.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_cell_names_are_refused_wherever_they_come_from() {
        for bad in ["a_b", "", &"x".repeat(60), "a b", "a/b"] {
            let e = Cell::new(bad).unwrap_err().to_string();
            assert!(e.contains("1 to 32 characters"), "{bad:?}: {e}");
        }
        assert!(Cell::new("a-b").is_ok());
        // No good name's prefix is the start of another good name's prefix.
        assert!(!cell_prefix("a-b").starts_with(&cell_prefix("a")));
    }

    #[test]
    fn cells_are_isolated_and_clean_up() {
        let name = format!("rt{}", std::process::id());
        let a = Cell::new(&name).unwrap();
        {
            let node = a.node("t").unwrap();
            let svc = a.pubsub::<Heartbeat>(&node, &catalogue::HEARTBEAT).unwrap();
            let p = svc.publisher_builder().create().unwrap();
            let s = svc.subscriber_builder().create().unwrap();
            p.send_copy(Heartbeat {
                seq: 5,
                ..Default::default()
            })
            .unwrap();
            assert_eq!(s.receive().unwrap().unwrap().seq, 5);
            // Another cell does not see this one's service.
            let b = Cell::new(&format!("{name}b")).unwrap();
            let nb = b.node("t").unwrap();
            let sb = b.pubsub::<Heartbeat>(&nb, &catalogue::HEARTBEAT).unwrap();
            let sub_b = sb.subscriber_builder().create().unwrap();
            p.send_copy(Heartbeat {
                seq: 6,
                ..Default::default()
            })
            .unwrap();
            assert!(sub_b.receive().unwrap().is_none());
        }
        assert_eq!(a.node_count(), 0);
        a.remove_leftovers();
        Cell::new(&format!("{name}b")).unwrap().remove_leftovers();
        let left = a.shm_files();
        assert!(left.is_empty(), "left in /dev/shm: {left:?}");
    }

    #[test]
    fn an_empty_file_left_by_a_killed_process_is_removed_and_a_fresh_one_kept() {
        let name = format!("t-unsized-{}", std::process::id());
        let cell = Cell::new(&name).unwrap();
        let prefix = cell_prefix(&name);
        let old = std::path::PathBuf::from(format!("/dev/shm/{prefix}abc_1.dynamic"));
        let fresh = std::path::PathBuf::from(format!("/dev/shm/{prefix}abc_2.dynamic"));
        let f = std::fs::File::create(&old).unwrap();
        f.set_modified(std::time::SystemTime::now() - Duration::from_secs(60))
            .unwrap();
        std::fs::File::create(&fresh).unwrap();
        // Another cell's empty file is not this cell's to remove.
        let other = std::path::PathBuf::from(format!(
            "/dev/shm/{}abc.dynamic",
            cell_prefix(&format!("{name}x"))
        ));
        let g = std::fs::File::create(&other).unwrap();
        g.set_modified(std::time::SystemTime::now() - Duration::from_secs(60))
            .unwrap();
        cell.cleanup_dead_nodes();
        let (o, fr, ot) = (old.exists(), fresh.exists(), other.exists());
        for p in [&old, &fresh, &other] {
            let _ = std::fs::remove_file(p);
        }
        assert!(!o, "the old empty file was kept");
        assert!(fr, "a file still being made was removed");
        assert!(ot, "another cell's file was removed");
    }
}
