//! `pickcell swap planner`: asks a running daemon to swap its planner process, waits for the
//! outcome and says it (active after how long, or aborted and why).

use crate::orders::Control;
use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use runtime::CellConfig;
use shared_types::{control, swap_state};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum SwapCmd {
    /// Start a new planner process beside the active one: it runs in shadow (its plans are
    /// checked, not released) until it has planned `planner.swap-shadow-cycles` cycles in a
    /// row within budget, then becomes active at a cycle boundary and the old one exits. A new
    /// planner that fails to start, dies or misses its budget is aborted; the old one stays.
    Planner(SwapArgs),
}

#[derive(Args)]
pub struct SwapArgs {
    /// Cell name of the running daemon (default: cell.name of the config).
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
    /// Another planner executable (any program that speaks the planner's services, see
    /// docs/services.md; it gets `--cell NAME --config FILE [--set K=V…] --generation G`).
    /// Default: pickcell's own planner.
    #[arg(long, value_name = "PATH")]
    exe: Option<PathBuf>,
    /// Another config file for the new planner (default: the cell's).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// A setting for the new planner over its config, `section.key=VALUE` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Go back to the planner generation that was active before the current one (it starts
    /// again as a new generation, through the same shadow).
    #[arg(long, conflicts_with_all = ["exe", "config", "set"])]
    rollback: bool,
    /// Give up waiting for the outcome after this long, seconds (the swap itself goes on).
    #[arg(long, default_value_t = 180.0)]
    timeout_s: f64,
    /// Print the outcome as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn swap_cmd(c: SwapCmd) -> Result<()> {
    let SwapCmd::Planner(a) = c;
    // Check what the new planner will load here, where the person who asked can read why.
    let config = match &a.config {
        Some(p) => Some(
            std::fs::canonicalize(p).with_context(|| format!("planner config {}", p.display()))?,
        ),
        None => None,
    };
    let cfg = CellConfig::load_with(config.as_deref(), &a.set)
        .context("the new planner's configuration")?;
    let exe = match &a.exe {
        Some(e) => {
            let abs = std::fs::canonicalize(e)
                .with_context(|| format!("planner executable {}", e.display()))?;
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&abs)?.permissions().mode();
            if !abs.is_file() || mode & 0o111 == 0 {
                bail!(
                    "planner executable {}: not an executable file (chmod +x it)",
                    abs.display()
                );
            }
            Some(abs)
        }
        None => None,
    };
    let text = if a.rollback {
        "rollback".to_string()
    } else {
        supervisor::swap::request_text(exe.as_deref(), config.as_deref(), &a.set)
    };
    if text.len() > 255 {
        bail!(
            "the swap request is {} bytes and a control message holds 255: put the settings in a config file and pass it with --config",
            text.len()
        );
    }
    let name = a.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
    let ctl = Control::connect(&name)?;
    let t0 = Instant::now();
    let r = ctl.ask(control::SWAP_PLANNER, &text, 10.0)?;
    if r.code != 0 {
        bail!("the daemon refused the swap: {}", r.message.as_str());
    }
    let generation = r.swap_generation;
    if !a.json {
        println!("{}", r.message.as_str());
    }
    let mut active_ms: Option<f64> = None;
    let mut last = String::new();
    loop {
        let s = ctl.ask(control::SWAP_STATUS, &generation.to_string(), 10.0)?;
        let msg = s.message.as_str().to_string();
        if s.swap_state >= swap_state::DRAINING && active_ms.is_none() {
            active_ms = Some(t0.elapsed().as_secs_f64() * 1e3);
        }
        if !a.json && msg != last {
            println!("  {msg}");
            last = msg.clone();
        }
        match s.swap_state {
            swap_state::DONE => {
                let ms = active_ms.unwrap_or_default();
                if a.json {
                    println!(
                        "{{\"generation\":{generation},\"outcome\":\"active\",\"command_to_active_ms\":{ms:.1},\"message\":{}}}",
                        json_string(&msg)
                    );
                } else {
                    println!("planner generation {generation} active {ms:.0} ms after the command");
                }
                return Ok(());
            }
            swap_state::ABORTED => {
                if a.json {
                    println!(
                        "{{\"generation\":{generation},\"outcome\":\"aborted\",\"message\":{}}}",
                        json_string(&msg)
                    );
                }
                bail!("{msg}");
            }
            swap_state::NONE => bail!("the daemon lost track of the swap: {msg}"),
            _ => {}
        }
        if t0.elapsed().as_secs_f64() > a.timeout_s {
            bail!(
                "no outcome within {} s ({msg}); the swap goes on: `pickcell status` shows it",
                a.timeout_s
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}
