//! `comix summarize`: print the seeds table of `learner::summarize`.

use learner::summarize::{
    GroupReport, RunReport, SummarizeOptions, Target, group_runs, summarize_run,
};

use crate::cli::SummarizeArgs;

pub(crate) fn run(args: SummarizeArgs) -> anyhow::Result<()> {
    let opts = SummarizeOptions {
        episodes: args.episodes,
        seed: args.seed,
        target: Target {
            team_return: args.target_return,
            success: args.target_success,
        },
    };
    let mut reports = Vec::new();
    for dir in &args.runs {
        match summarize_run(dir, &opts) {
            Ok(r) => reports.push(r),
            // A run without a policy yet (still warming up) or a stray directory: say so, go on.
            Err(e) => eprintln!("skipping {}: {:#}", dir.display(), anyhow::Error::from(e)),
        }
    }
    anyhow::ensure!(!reports.is_empty(), "no run could be summarized");
    let groups = group_runs(reports, &opts)?;
    print_heading(&opts);
    for g in &groups {
        print_group(g);
        if !args.group {
            for r in &g.runs {
                print_run(r);
            }
        }
        if args.json {
            println!("{}", serde_json::to_string(g)?);
        }
    }
    Ok(())
}

/// The line above a seeds table: how the policies were evaluated and what the target is.
pub(crate) fn print_heading(opts: &SummarizeOptions) {
    println!(
        "final and best policies, {} episodes of env seed {}; target: return ≥ {} and all home ≥ {:.0} % (Predator-Prey: captures ≥ 4× random and ≥ random + 2)",
        opts.episodes,
        opts.seed,
        opts.target.team_return,
        100.0 * opts.target.success
    );
}

fn pm((mean, half): (f64, f64)) -> String {
    format!("{mean:.2} ± {half:.2}")
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |s| format!("{:.0} %", 100.0 * s))
}

pub(crate) fn print_group(g: &GroupReport) {
    let success = g.final_success.map_or(String::new(), |(m, h)| {
        format!(" / {:.0} ± {:.0} % home", 100.0 * m, 100.0 * h)
    });
    let caught_ci =
        |c: Option<(f64, f64)>| c.map_or(String::new(), |c| format!(", {} caught", pm(c)));
    let random_caught = g.random_captures.map_or(String::new(), |c| {
        format!(
            ", {c:.2} caught; target ≥ {:.2} caught",
            learner::summarize::capture_target(c)
        )
    });
    println!(
        "{}: {} runs | final {}{}{} | best {}{} | final at target {}/{} | ever at target {}/{} | random {:.2} ({}){}",
        g.group,
        g.runs.len(),
        pm(g.final_return),
        success,
        caught_ci(g.final_captures),
        g.best_return.map_or("-".into(), pm),
        caught_ci(g.best_captures),
        g.final_met,
        g.runs.len(),
        g.ever_met,
        g.runs.len(),
        g.random.0,
        pct(g.random.1),
        random_caught,
    );
}

/// `" / 1.25 caught"` where the evaluation counts captures (Predator-Prey).
fn caught(e: &comix::play::PlaySummary) -> String {
    e.mean_captures
        .map_or(String::new(), |c| format!(" / {c:.2} caught"))
}

pub(crate) fn print_run(r: &RunReport) {
    let best = r.best_eval.as_ref().map_or("-".into(), |e| {
        format!(
            "{:.2} / {}{}",
            e.mean_team_return,
            pct(e.success_rate),
            caught(e)
        )
    });
    let met = r.first_met.map_or("never".into(), |(steps, wall)| {
        format!("{steps} env steps, {wall:.0} s")
    });
    println!(
        "  seed {:>3}: final {:.2} / {}{} | best {} | first at target {} | lowest after {} | {} env steps{}",
        r.seed,
        r.final_eval.mean_team_return,
        pct(r.final_eval.success_rate),
        caught(&r.final_eval),
        best,
        met,
        r.min_after_met.map_or("-".into(), |m| format!("{m:.2}")),
        r.env_steps,
        if r.finished { "" } else { " (stopped early)" },
    );
}
