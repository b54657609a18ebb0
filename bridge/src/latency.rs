//! Latency statistics: HDR histograms of nanosecond intervals with the
//! percentiles every session prints (p50, p99, p99.9, max), and the named set
//! of them a teleop session keeps per stage.

use std::collections::BTreeMap;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// A histogram of intervals in nanoseconds (1 ns to 100 s, 3 significant digits).
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    h: Histogram<u64>,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// Percentiles of a histogram, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Mean (µs).
    pub mean_us: f64,
    /// Median (µs).
    pub p50_us: f64,
    /// 90th percentile (µs).
    #[serde(default)]
    pub p90_us: f64,
    /// 99th percentile (µs).
    pub p99_us: f64,
    /// 99.9th percentile (µs).
    pub p999_us: f64,
    /// Largest sample (µs).
    pub max_us: f64,
}

impl LatencyHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        LatencyHistogram {
            h: Histogram::new_with_bounds(1, 100_000_000_000, 3)
                .expect("static histogram bounds are valid"),
        }
    }

    /// Records `ns` (clamped into the histogram's range).
    pub fn record(&mut self, ns: u64) {
        self.h.saturating_record(ns.max(1));
    }

    /// Records the interval from `start_ns` to `end_ns` (0 if negative).
    pub fn record_between(&mut self, start_ns: u64, end_ns: u64) {
        self.record(end_ns.saturating_sub(start_ns));
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &LatencyHistogram) {
        // Same bounds by construction, so adding cannot fail.
        let _ = self.h.add(&other.h);
    }

    /// Samples recorded.
    pub fn len(&self) -> u64 {
        self.h.len()
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }

    /// The percentiles.
    pub fn summary(&self) -> LatencySummary {
        if self.h.is_empty() {
            return LatencySummary::default();
        }
        let us = |v: u64| v as f64 / 1000.0;
        LatencySummary {
            count: self.h.len(),
            mean_us: self.h.mean() / 1000.0,
            p50_us: us(self.h.value_at_quantile(0.5)),
            p90_us: us(self.h.value_at_quantile(0.9)),
            p99_us: us(self.h.value_at_quantile(0.99)),
            p999_us: us(self.h.value_at_quantile(0.999)),
            max_us: us(self.h.max()),
        }
    }
}

/// Named histograms (one per measured interval), printed in name order.
#[derive(Debug, Clone, Default)]
pub struct LatencySet {
    by_name: BTreeMap<&'static str, LatencyHistogram>,
}

impl LatencySet {
    /// Records `ns` under `name`.
    pub fn record(&mut self, name: &'static str, ns: u64) {
        self.by_name.entry(name).or_default().record(ns);
    }

    /// Records `end_ns - start_ns` under `name`, when `start_ns` is set.
    pub fn record_between(&mut self, name: &'static str, start_ns: u64, end_ns: u64) {
        if start_ns != 0 {
            self.by_name
                .entry(name)
                .or_default()
                .record_between(start_ns, end_ns);
        }
    }

    /// Adds every histogram of `other`.
    pub fn merge(&mut self, other: &LatencySet) {
        for (k, v) in &other.by_name {
            self.by_name.entry(k).or_default().merge(v);
        }
    }

    /// The histogram `name`, if anything was recorded under it.
    pub fn get(&self, name: &str) -> Option<&LatencyHistogram> {
        self.by_name.get(name)
    }

    /// Summaries by name.
    pub fn summaries(&self) -> BTreeMap<String, LatencySummary> {
        self.by_name
            .iter()
            .map(|(k, v)| (k.to_string(), v.summary()))
            .collect()
    }

    /// A table: name, count, p50, p99, p99.9, max (µs), its columns as
    /// wide as their widest cell (see [`text_table`]).
    pub fn table(&self) -> String {
        let header = ["latency (us)", "count", "p50", "p99", "p99.9", "max"].map(String::from);
        let rows: Vec<Vec<String>> = self
            .by_name
            .iter()
            .map(|(k, v)| {
                let m = v.summary();
                vec![
                    k.to_string(),
                    m.count.to_string(),
                    format!("{:.1}", m.p50_us),
                    format!("{:.1}", m.p99_us),
                    format!("{:.1}", m.p999_us),
                    format!("{:.1}", m.max_us),
                ]
            })
            .collect();
        text_table(&header, &rows)
    }
}

/// Lays out a plain-text table, one line per row after the header: the
/// first column left-aligned, the others right-aligned, each column as wide
/// as its widest cell (in characters) and columns two spaces apart, so no
/// figure, however wide, runs into its neighbour. Missing cells are blank.
pub fn text_table(header: &[String], rows: &[Vec<String>]) -> String {
    let ncol = std::iter::once(header.len())
        .chain(rows.iter().map(Vec::len))
        .max()
        .unwrap_or(0);
    let mut width = vec![0usize; ncol];
    for row in std::iter::once(header).chain(rows.iter().map(Vec::as_slice)) {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let mut s = String::new();
    for row in std::iter::once(header).chain(rows.iter().map(Vec::as_slice)) {
        let mut line = String::new();
        for (j, w) in width.iter().enumerate() {
            let cell = row.get(j).map_or("", String::as_str);
            if j == 0 {
                line.push_str(&format!("{cell:<w$}"));
            } else {
                line.push_str(&format!("  {cell:>w$}"));
            }
        }
        s.push_str(line.trim_end());
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = LatencyHistogram::new();
        for i in 1..=1000u64 {
            h.record(i * 1000); // 1..1000 µs
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((s.p50_us - 500.0).abs() < 1.0, "{s:?}");
        assert!((s.p90_us - 900.0).abs() < 1.0, "{s:?}");
        assert!((s.p99_us - 990.0).abs() < 1.5, "{s:?}");
        assert!((s.max_us - 1000.0).abs() < 1.5, "{s:?}");
        let mut set = LatencySet::default();
        set.record_between("hop", 0, 5); // unset start: ignored
        set.record_between("hop", 10, 5); // negative: 0 -> 1 ns
        assert_eq!(set.get("hop").map(|h| h.len()), Some(1));
        assert!(set.table().contains("hop"));
    }

    #[test]
    fn table_columns_stay_apart_when_a_figure_is_wide() {
        let mut set = LatencySet::default();
        // 100 s max: "100000000.0" is wider than the old 9-character column.
        set.record(
            "a.very.long.interval.name.wider.than.the.old.forty.six",
            100_000_000_000,
        );
        set.record("hop", 1_000);
        let t = set.table();
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 3, "{t}");
        let long = lines
            .iter()
            .find(|l| l.starts_with("a.very"))
            .expect("the long row");
        let cells: Vec<&str> = long.split_whitespace().collect();
        assert_eq!(cells.len(), 6, "every figure its own column: {t}");
        assert!(cells[5].parse::<f64>().is_ok_and(|m| m > 9.9e7), "{t}");
        // Right-aligned columns end at the same place on every line.
        let ends = |l: &str| l.len();
        assert!(lines.iter().all(|l| ends(l) == ends(lines[0])), "{t}");
    }
}
