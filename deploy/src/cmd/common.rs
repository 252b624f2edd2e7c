//! What the training commands share: the Ctrl-C flag and the evaluation printout.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use comix::config::Config;
use comix::play::PlaySummary;

/// A flag raised by the first Ctrl-C (finish the step, checkpoint, stop); a second exits.
pub(crate) fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || {
        if s.swap(true, Ordering::SeqCst) {
            // Second Ctrl-C: give up on a clean stop.
            std::process::exit(130);
        }
        eprintln!(
            "\nstopping: finishing the step and writing a checkpoint (Ctrl-C again to abort)"
        );
    })
    .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

/// Print an evaluation's summary for the terminal.
pub(crate) fn print_eval(cfg: &Config, ev: &PlaySummary) {
    let how = if cfg.eval.epsilon > 0.0 {
        format!("ε-greedy (ε = {})", cfg.eval.epsilon)
    } else {
        "greedy".to_string()
    };
    println!("{}: {how} evaluation, {} episodes", cfg.name, ev.episodes);
    println!(
        "  team return   {:.3} ± {:.3}",
        ev.mean_team_return, ev.std_team_return
    );
    if let Some(s) = ev.success_rate {
        println!("  all home      {:.1} %", 100.0 * s);
    }
    if let Some(c) = ev.mean_captures {
        println!("  captures      {c:.3}");
    }
    println!("  mean length   {:.1}", ev.mean_length);
    println!("  coord rate    {:.3}", ev.coord_rate);
}
