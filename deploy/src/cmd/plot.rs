//! `comix plot`: learning curves from runs' `metrics.jsonl` (plotters, PNG).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;

use crate::cli::{PlotArgs, XAxis};
use learner::summarize::group_name;

/// Curves with at most this many points get a marker on each.
const MARKERS_UP_TO: usize = 200;

/// One curve: (x, y) points sorted by x.
type Series = Vec<(f64, f64)>;

/// A labelled curve, with a (low, high) band when it aggregates several runs.
type Curve = (String, Series, Option<(Series, Series)>);

fn read_series(run: &Path, metric: &str, x: XAxis, smooth: usize) -> anyhow::Result<Series> {
    let path = run.join("metrics.jsonl");
    let (records, _bad) = learner::metrics::read_records(&path)?;
    let xkey = match x {
        XAxis::Updates => "updates",
        XAxis::EnvSteps => "env_steps",
    };
    let mut pts: Series = records
        .iter()
        .filter_map(|r| Some((r.get(xkey)?.as_f64()?, r.get(metric)?.as_f64()?)))
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    if smooth > 1 {
        let ys: Vec<f64> = pts.iter().map(|p| p.1).collect();
        for (i, p) in pts.iter_mut().enumerate() {
            let lo = i.saturating_sub(smooth - 1);
            p.1 = ys[lo..=i].iter().sum::<f64>() / (i - lo + 1) as f64;
        }
    }
    Ok(pts)
}

/// Mean and min/max across the runs present at each x of the union of their x values: a run is
/// present from its first point to its last (holding its latest value in between), never
/// carried past its end; the fourth series counts the runs present.
fn aggregate(series: &[Series]) -> (Series, Series, Series, Vec<usize>) {
    let mut xs: Vec<f64> = series.iter().flat_map(|s| s.iter().map(|p| p.0)).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let (mut mean, mut lo, mut hi, mut count) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &x in &xs {
        let vals: Vec<f64> = series
            .iter()
            .filter(|s| s.first().is_some_and(|p| p.0 <= x) && s.last().is_some_and(|p| x <= p.0))
            .filter_map(|s| s.iter().take_while(|p| p.0 <= x).last().map(|p| p.1))
            .collect();
        if vals.is_empty() {
            continue;
        }
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        mean.push((x, m));
        lo.push((x, vals.iter().copied().fold(f64::INFINITY, f64::min)));
        hi.push((x, vals.iter().copied().fold(f64::NEG_INFINITY, f64::max)));
        count.push(vals.len());
    }
    (mean, lo, hi, count)
}

pub(crate) fn run(args: PlotArgs) -> anyhow::Result<()> {
    let mut curves: Vec<Curve> = Vec::new();
    if args.group {
        let mut groups: BTreeMap<String, Vec<Series>> = BTreeMap::new();
        for run in &args.runs {
            let s = read_series(run, &args.metric, args.x, args.smooth)?;
            groups.entry(group_name(run)).or_default().push(s);
        }
        for (name, list) in groups {
            let n = list.len();
            let (mean, lo, hi, count) = aggregate(&list);
            let fewer = count.iter().any(|&c| c < n);
            curves.push((
                format!(
                    "{name} (mean of {n}{}, band = min..max)",
                    if fewer { " where present" } else { "" }
                ),
                mean,
                Some((lo, hi)),
            ));
        }
    } else {
        for run in &args.runs {
            let name = run
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            curves.push((
                name,
                read_series(run, &args.metric, args.x, args.smooth)?,
                None,
            ));
        }
    }
    anyhow::ensure!(
        curves.iter().any(|c| !c.1.is_empty()),
        "no run has metric {:?} in its metrics.jsonl",
        args.metric
    );
    draw(&args.out, &args, &curves).with_context(|| format!("drawing {}", args.out.display()))?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn draw(out: &PathBuf, args: &PlotArgs, curves: &[Curve]) -> anyhow::Result<()> {
    let all = curves.iter().flat_map(|c| {
        c.1.iter()
            .chain(c.2.iter().flat_map(|b| b.0.iter().chain(b.1.iter())))
    });
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    for &y in &args.hline {
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let pad = (y1 - y0) * 0.05;
    let root = BitMapBackend::new(out, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let title = args.title.clone().unwrap_or_else(|| args.metric.clone());
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc(match args.x {
            XAxis::Updates => "updates",
            XAxis::EnvSteps => "env steps",
        })
        .y_desc(args.metric.as_str())
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (i, (name, pts, band)) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        if let Some((lo, hi)) = band {
            let mut poly: Vec<(f64, f64)> = hi.clone();
            poly.extend(lo.iter().rev());
            chart
                .draw_series(std::iter::once(Polygon::new(poly, color.mix(0.2).filled())))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        // Markers on the measured points (evaluations are a few dozen), not on dense curves.
        if pts.len() <= MARKERS_UP_TO {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
    }
    for &y in &args.hline {
        chart
            .draw_series(DashedLineSeries::new(
                [(x0, y), (x1, y)],
                6,
                4,
                BLACK.mix(0.6).stroke_width(1),
            ))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(format!("y = {y}"))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.6)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_suffixes_group_runs() {
        assert_eq!(group_name(Path::new("runs/switch-s0")), "switch");
        assert_eq!(group_name(Path::new("runs/switch_seed12")), "switch");
        assert_eq!(group_name(Path::new("runs/gated")), "gated");
    }

    #[test]
    fn aggregate_takes_mean_and_band() {
        let a = vec![(0.0, 1.0), (10.0, 3.0)];
        let b = vec![(0.0, 3.0), (10.0, 5.0)];
        let (m, lo, hi, n) = aggregate(&[a, b]);
        assert_eq!(m, vec![(0.0, 2.0), (10.0, 4.0)]);
        assert_eq!(lo[1], (10.0, 3.0));
        assert_eq!(hi[1], (10.0, 5.0));
        assert_eq!(n, vec![2, 2]);
    }

    #[test]
    fn a_shorter_run_is_not_carried_past_its_end() {
        let long = vec![(0.0, 1.0), (10.0, 3.0), (20.0, 5.0)];
        let short = vec![(0.0, 3.0), (10.0, 9.0)];
        let (m, lo, hi, n) = aggregate(&[long, short]);
        assert_eq!(n, vec![2, 2, 1]);
        assert_eq!(m[2], (20.0, 5.0), "only the long run is there at 20");
        assert_eq!(
            (lo[2], hi[2]),
            ((20.0, 5.0), (20.0, 5.0)),
            "no band from a run that ended"
        );
    }
}
