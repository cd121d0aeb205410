//! The fixed-rate control loop: absolute deadlines (no drift), the measured period of every tick,
//! its jitter against the nominal period, and overruns (a tick that woke a whole period or more
//! late; the missed ticks are skipped, not caught up in a burst).

use hdrhistogram::Histogram;
use runtime::monotonic_ns;

/// Period and jitter statistics of a control loop.
#[derive(Debug, Clone)]
pub struct LoopStats {
    /// Nominal period, ns.
    pub nominal_ns: u64,
    /// Measured periods (tick to tick), ns.
    pub period: Histogram<u64>,
    /// |period − nominal|, ns.
    pub jitter: Histogram<u64>,
    /// Ticks that woke at least one full period late.
    pub overruns: u64,
    /// Ticks run.
    pub ticks: u64,
}

impl LoopStats {
    fn new(nominal_ns: u64) -> LoopStats {
        // Auto-resizing with 3 significant figures: only a sigfig above 5 fails, so the
        // fallback (2 figures) is never needed in practice.
        let h = || match Histogram::<u64>::new(3) {
            Ok(h) => h,
            Err(_) => {
                Histogram::<u64>::new(2).unwrap_or_else(|_| unreachable!("sigfig 2 is valid"))
            }
        };
        LoopStats {
            nominal_ns,
            period: h(),
            jitter: h(),
            overruns: 0,
            ticks: 0,
        }
    }

    /// Clears the histograms (overruns and ticks keep counting).
    pub fn reset_window(&mut self) {
        self.period.reset();
        self.jitter.reset();
    }
}

/// Asks for SCHED_FIFO at `priority` (1–99) for the calling thread, as a robot controller's
/// loop runs; 0 leaves the scheduling alone. Returns the OS error when refused.
pub fn set_realtime(priority: u32) -> Result<(), std::io::Error> {
    if priority == 0 {
        return Ok(());
    }
    let p = libc::sched_param {
        sched_priority: priority.min(99) as i32,
    };
    // SAFETY: sched_setscheduler on the calling thread (pid 0) with a valid, initialised param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// A loop that ticks every `period`.
pub struct ControlLoop {
    period_ns: u64,
    next_ns: u64,
    last_ns: u64,
    /// Statistics since the last window reset.
    pub window: LoopStats,
    /// Statistics since the start.
    pub total: LoopStats,
}

impl ControlLoop {
    /// A loop at `hz` (at least 1 Hz) whose first tick is now.
    pub fn new(hz: f64) -> ControlLoop {
        let period_ns = (1e9 / hz.max(1.0)) as u64;
        let now = monotonic_ns();
        ControlLoop {
            period_ns,
            next_ns: now,
            last_ns: 0,
            window: LoopStats::new(period_ns),
            total: LoopStats::new(period_ns),
        }
    }

    /// Nominal period, s.
    pub fn period_s(&self) -> f64 {
        self.period_ns as f64 * 1e-9
    }

    /// Sleeps until the next tick and returns the time since the previous one, s.
    pub fn wait(&mut self) -> f64 {
        let now = monotonic_ns();
        if now < self.next_ns {
            std::thread::sleep(std::time::Duration::from_nanos(self.next_ns - now));
        }
        let now = monotonic_ns();
        let late = now.saturating_sub(self.next_ns);
        if late >= self.period_ns {
            self.window.overruns += 1;
            self.total.overruns += 1;
            // Skip the ticks that were missed, keep the grid.
            self.next_ns += (late / self.period_ns) * self.period_ns;
        }
        self.next_ns += self.period_ns;
        let dt_ns = if self.last_ns == 0 {
            self.period_ns
        } else {
            now - self.last_ns
        };
        if self.last_ns != 0 {
            let jitter = dt_ns.abs_diff(self.period_ns).max(1);
            for s in [&mut self.window, &mut self.total] {
                let _ = s.period.record(dt_ns.max(1));
                let _ = s.jitter.record(jitter);
                s.ticks += 1;
            }
        }
        self.last_ns = now;
        dt_ns as f64 * 1e-9
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stall_counts_as_an_overrun_and_the_grid_is_kept() {
        let mut l = ControlLoop::new(1000.0);
        for _ in 0..20 {
            l.wait();
        }
        let before = l.total.overruns;
        std::thread::sleep(std::time::Duration::from_millis(5));
        l.wait();
        assert!(
            l.total.overruns > before,
            "a 5 ms stall at 1 kHz is an overrun"
        );
        // Periods are measured tick to tick: the stall shows up as one long period.
        assert!(l.total.period.max() >= 5_000_000);
        assert_eq!(l.total.ticks, 20);
        l.window.reset_window();
        assert_eq!(l.window.period.len(), 0);
        assert!(!l.total.period.is_empty());
    }
}
