//! Training logs: one CSV row per epoch or iteration (`log.csv` in the run
//! folder, appended on `--resume`) and PNG plots of its columns
//! (`curves.png`), drawn with plotters' bitmap backend.

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use super::error::{io_err, Result, TrainError};

/// One row of the log; absent values are written empty.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LogRow {
    /// Epoch (BC) or iteration (PPO), from 1.
    pub iteration: usize,
    /// Environment steps so far (PPO).
    pub env_steps: Option<u64>,
    /// Training loss (BC: its loss; PPO: total loss).
    pub train_loss: Option<f64>,
    /// Validation loss (BC).
    pub valid_loss: Option<f64>,
    /// Surrogate loss (PPO).
    pub surrogate_loss: Option<f64>,
    /// Value loss (PPO).
    pub value_loss: Option<f64>,
    /// Mean policy entropy.
    pub entropy: Option<f64>,
    /// BC loss (BC-PPO).
    pub bc_loss: Option<f64>,
    /// lambda_BC (BC-PPO).
    pub bc_coef: Option<f64>,
    /// Mean KL between old and new policy (PPO).
    pub kl: Option<f64>,
    /// Learning rate.
    pub lr: Option<f64>,
    /// Mean reward per step of the rollout.
    pub mean_reward: Option<f64>,
    /// Mean return of the episodes finished this iteration.
    pub mean_return: Option<f64>,
    /// Success rate of the episodes finished this iteration (training policy).
    pub success: Option<f64>,
    /// Success rate of the deterministic evaluation, when one ran.
    pub eval_success: Option<f64>,
    /// Mean gradient norm before clipping.
    pub grad_norm: Option<f64>,
    /// Environment steps per second (PPO) or samples per second (BC).
    pub steps_per_s: Option<f64>,
    /// Seconds since the start of the run.
    pub seconds: f64,
    /// Mean discriminator loss of the iteration's steps (GAIL).
    pub disc_loss: Option<f64>,
    /// Fraction of pairs the discriminator put on the right side (GAIL).
    pub disc_accuracy: Option<f64>,
    /// The critic's `E_expert[D] - E_policy[D]` (GAIL; the Wasserstein
    /// estimate of Wd-GAIL).
    pub wasserstein: Option<f64>,
    /// The gradient penalty before its weight lambda_GP (GAIL).
    pub grad_penalty: Option<f64>,
}

/// The CSV header; GAIL's columns come after `seconds`, so logs written
/// before them keep their positions when a resumed run appends.
const COLUMNS: [&str; 22] = [
    "iteration",
    "env_steps",
    "train_loss",
    "valid_loss",
    "surrogate_loss",
    "value_loss",
    "entropy",
    "bc_loss",
    "bc_coef",
    "kl",
    "lr",
    "mean_reward",
    "mean_return",
    "success",
    "eval_success",
    "grad_norm",
    "steps_per_s",
    "seconds",
    "disc_loss",
    "disc_accuracy",
    "wasserstein",
    "grad_penalty",
];

impl LogRow {
    fn values(&self) -> Vec<Option<f64>> {
        vec![
            Some(self.iteration as f64),
            self.env_steps.map(|v| v as f64),
            self.train_loss,
            self.valid_loss,
            self.surrogate_loss,
            self.value_loss,
            self.entropy,
            self.bc_loss,
            self.bc_coef,
            self.kl,
            self.lr,
            self.mean_reward,
            self.mean_return,
            self.success,
            self.eval_success,
            self.grad_norm,
            self.steps_per_s,
            Some(self.seconds),
            self.disc_loss,
            self.disc_accuracy,
            self.wasserstein,
            self.grad_penalty,
        ]
    }
}

/// An append-only CSV log.
pub struct CsvLog {
    file: std::fs::File,
    path: std::path::PathBuf,
}

impl CsvLog {
    /// Opens `path`; `append` keeps existing rows (resume), otherwise the
    /// file is truncated. A header is written to a new or empty file.
    pub fn open(path: &Path, append: bool) -> Result<Self> {
        let exists = path.is_file()
            && std::fs::metadata(path)
                .map(|m| m.len() > 0)
                .unwrap_or(false);
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(path)
            .map_err(io_err(path))?;
        if !(append && exists) {
            writeln!(file, "{}", COLUMNS.join(",")).map_err(io_err(path))?;
        }
        Ok(CsvLog {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Appends a row and flushes.
    pub fn write(&mut self, row: &LogRow) -> Result<()> {
        let cells: Vec<String> = row
            .values()
            .iter()
            .map(|v| v.map(|x| format!("{x}")).unwrap_or_default())
            .collect();
        writeln!(self.file, "{}", cells.join(",")).map_err(io_err(&self.path))?;
        self.file.flush().map_err(io_err(&self.path))
    }
}

/// A named column of (iteration, value) points.
pub type Column = (String, Vec<(f64, f64)>);

/// Reads a log written by [`CsvLog`]: the column names and, per column,
/// the (iteration, value) points present.
pub fn read_csv(path: &Path) -> Result<Vec<Column>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| TrainError::Parse {
            path: path.to_path_buf(),
            detail: "empty log".into(),
        })?
        .split(',')
        .map(String::from)
        .collect();
    let mut cols: Vec<Column> = header.iter().map(|h| (h.clone(), Vec::new())).collect();
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        let Some(x) = cells.first().and_then(|c| c.parse::<f64>().ok()) else {
            continue;
        };
        for (j, c) in cells.iter().enumerate().skip(1) {
            if let (Some(col), Ok(v)) = (cols.get_mut(j), c.parse::<f64>()) {
                if v.is_finite() {
                    col.1.push((x, v));
                }
            }
        }
    }
    Ok(cols)
}

/// The evaluated success and the seconds since the run started logged at
/// `iteration` (the `eval_success` and `seconds` columns of its log);
/// `None` when the log has no evaluation there.
pub fn evaluation_at(path: &Path, iteration: usize) -> Result<Option<(f64, f64)>> {
    let cols = read_csv(path)?;
    let column = |name: &str| cols.iter().find(|(n, _)| n == name).map(|(_, p)| p);
    let (Some(success), Some(seconds)) = (column("eval_success"), column("seconds")) else {
        return Ok(None);
    };
    let at = |points: &[(f64, f64)]| points.iter().find(|p| p.0 == iteration as f64).map(|p| p.1);
    Ok(at(success).map(|rate| (rate, at(seconds).unwrap_or(0.0))))
}

fn register_font() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        for p in [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/Library/Fonts/Arial.ttf",
            "C:\\Windows\\Fonts\\arial.ttf",
        ] {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(
                    "sans-serif",
                    plotters::style::FontStyle::Normal,
                    bytes,
                )
                .is_ok()
                {
                    return true;
                }
            }
        }
        false
    })
}

/// The columns of a log worth a panel, in log order: not the bookkeeping
/// ones (iteration, env_steps, seconds), not empty, not constant over a
/// run of two or more points (an MSE run's entropy, a fixed learning rate),
/// and not the same points as a column already kept (BC's `eval_success`
/// repeats `success`).
pub fn plotted_series(cols: Vec<Column>) -> Vec<Column> {
    let skip = ["iteration", "env_steps", "seconds"];
    let mut kept: Vec<Column> = Vec::new();
    for (name, pts) in cols {
        let constant = pts.len() >= 2 && pts.iter().all(|p| p.1 == pts[0].1);
        if skip.contains(&name.as_str())
            || pts.is_empty()
            || constant
            || kept.iter().any(|(_, k)| *k == pts)
        {
            continue;
        }
        kept.push((name, pts));
    }
    kept
}

/// The y-axis label of a log column (its quantity and unit).
fn y_label(name: &str) -> &'static str {
    match name {
        "train_loss" | "valid_loss" | "surrogate_loss" | "value_loss" | "bc_loss" => "loss",
        "entropy" => "entropy (nats)",
        "bc_coef" => "lambda_BC",
        "kl" => "KL (nats)",
        "lr" => "learning rate",
        "mean_reward" => "reward per step",
        "mean_return" => "return",
        "success" | "eval_success" => "success rate",
        "grad_norm" => "gradient norm",
        "steps_per_s" => "per second",
        "disc_loss" => "discriminator loss",
        "disc_accuracy" => "discriminator accuracy",
        "wasserstein" => "E_E[D] - E_pi[D]",
        "grad_penalty" => "gradient penalty",
        _ => "value",
    }
}

/// Draws the columns of a CSV log that [`plotted_series`] keeps against
/// the iteration into a grid of panels in one PNG, the x axis labelled
/// `x_label` (`epoch` for BC, `iteration` for PPO) and each y axis with its
/// quantity. Titles and axis labels need a system TrueType font (DejaVu
/// Sans); without one the panels are drawn unlabelled. Returns the number
/// of panels.
pub fn plot_csv(csv: &Path, png: &Path, x_label: &str) -> Result<usize> {
    use plotters::prelude::*;
    let series = plotted_series(read_csv(csv)?);
    if series.is_empty() {
        return Ok(0);
    }
    let text = register_font();
    let ncol = 3usize;
    let nrow = series.len().div_ceil(ncol);
    let err = |e: String| TrainError::Parse {
        path: png.to_path_buf(),
        detail: format!("plotting: {e}"),
    };
    let root = BitMapBackend::new(png, (420 * ncol as u32, 300 * nrow as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly((nrow, ncol));
    for ((name, pts), area) in series.iter().zip(panels.iter()) {
        let (x0, x1) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (y0, y1) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let pad = ((y1 - y0).abs() * 0.05).max(1e-9);
        let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
        let mut builder = ChartBuilder::on(area);
        builder.margin(8);
        if text {
            builder
                .caption(name, ("sans-serif", 18))
                .x_label_area_size(40)
                .y_label_area_size(72);
        }
        let mut chart = builder
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| err(e.to_string()))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(x_label).y_desc(y_label(name));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), &BLUE))
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(series.len())
}

/// A progress report handed to the caller after each epoch or iteration
/// (the CLI draws a progress bar from it).
pub type Progress<'a> = &'a mut dyn FnMut(&LogRow, usize);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evaluation_at_reads_the_success_and_time_logged_at_an_iteration() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("log.csv");
        let mut log = CsvLog::open(&p, false).unwrap();
        for (it, s, t) in [(1, None, 1.0), (2, Some(0.5), 2.5), (3, Some(0.9), 4.0)]
            .into_iter()
            .chain([(4, Some(0.9), 6.0), (5, Some(0.2), 8.0)])
        {
            log.write(&LogRow {
                iteration: it,
                eval_success: s,
                seconds: t,
                ..Default::default()
            })
            .unwrap();
        }
        drop(log);
        // A later evaluation at the same success (the one a lower held-out
        // loss made `best`) is read at its own iteration.
        assert_eq!(evaluation_at(&p, 4).unwrap(), Some((0.9, 6.0)));
        assert_eq!(evaluation_at(&p, 2).unwrap(), Some((0.5, 2.5)));
        // No evaluation at that iteration, or no such iteration.
        assert_eq!(evaluation_at(&p, 1).unwrap(), None);
        assert_eq!(evaluation_at(&p, 9).unwrap(), None);
        let q = dir.path().join("none.csv");
        let mut log = CsvLog::open(&q, false).unwrap();
        log.write(&LogRow {
            iteration: 1,
            seconds: 1.0,
            ..Default::default()
        })
        .unwrap();
        drop(log);
        assert_eq!(evaluation_at(&q, 1).unwrap(), None);
    }

    #[test]
    fn plotted_series_skip_bookkeeping_empty_constant_and_duplicate_columns() {
        let col = |n: &str, v: &[f64]| -> Column {
            (
                n.to_string(),
                v.iter()
                    .enumerate()
                    .map(|(i, &y)| ((i + 1) as f64, y))
                    .collect(),
            )
        };
        let cols = vec![
            col("iteration", &[1.0, 2.0, 3.0]),
            col("train_loss", &[0.9, 0.5, 0.3]),
            col("entropy", &[1.4, 1.4, 1.4]),
            col("kl", &[]),
            col("success", &[0.0, 0.5, 1.0]),
            col("eval_success", &[0.0, 0.5, 1.0]),
            col("seconds", &[1.0, 2.0, 3.0]),
        ];
        let names: Vec<String> = plotted_series(cols).into_iter().map(|c| c.0).collect();
        assert_eq!(names, ["train_loss", "success"]);
        // One point is no evidence of a constant: a one-epoch run keeps it.
        let one = plotted_series(vec![col("entropy", &[1.4])]);
        assert_eq!(one.len(), 1);
        assert_eq!(y_label("valid_loss"), "loss");
    }

    #[test]
    fn plot_csv_draws_the_kept_panels() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("log.csv");
        let mut log = CsvLog::open(&p, false).unwrap();
        for it in 1..=3 {
            log.write(&LogRow {
                iteration: it,
                train_loss: Some(1.0 / it as f64),
                entropy: Some(1.4),
                success: Some(0.1 * it as f64),
                eval_success: Some(0.1 * it as f64),
                seconds: it as f64,
                ..Default::default()
            })
            .unwrap();
        }
        drop(log);
        let png = dir.path().join("curves.png");
        assert_eq!(plot_csv(&p, &png, "epoch").unwrap(), 2);
        assert!(png.is_file());
    }
}
