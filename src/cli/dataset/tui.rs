//! `dexbridge dataset tui`: a terminal browser for a dataset (ratatui on
//! crossterm). The episode list comes from the manifest index, so opening
//! is fast for any number of episodes; signals are read lazily for the
//! selected episode only. The file is re-read when a recorder replaces it.
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use dexbridge_datasets::curation;
use dexbridge_datasets::{Dataset, DemoInfo};
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Direction, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Cell, Chart, GraphType, Paragraph, Row, Table};
use ratatui::Frame;

/// The tag that marks an episode as excluded.
pub(crate) const EXCLUDED: &str = "excluded";

/// Signals the detail pane can chart.
const SIGNALS: [&str; 5] = [
    "arm joint targets",
    "hand joint targets",
    "cube height",
    "reward",
    "tracking staleness",
];

/// Control period (s) assumed when a dataset records no usable control
/// rate: the simulator's 10 ms.
const DEFAULT_CONTROL_DT_S: f64 = 0.01;

/// Simulated duration (s) of `steps` control steps at `rate_hz`: the time
/// the episode took in the simulator, whatever the wall time of its
/// recording (a `--fast` one runs many times faster than real time).
pub(crate) fn sim_seconds(steps: u64, rate_hz: f64) -> f64 {
    let dt = if rate_hz.is_finite() && rate_hz > 0.0 {
        1.0 / rate_hz
    } else {
        DEFAULT_CONTROL_DT_S
    };
    steps as f64 * dt
}

/// Columns the list can be sorted by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SortKey {
    Index,
    Length,
    Duration,
    Success,
    Source,
}

impl SortKey {
    fn next(self) -> Self {
        match self {
            SortKey::Index => SortKey::Length,
            SortKey::Length => SortKey::Duration,
            SortKey::Duration => SortKey::Success,
            SortKey::Success => SortKey::Source,
            SortKey::Source => SortKey::Index,
        }
    }

    fn name(self) -> &'static str {
        match self {
            SortKey::Index => "index",
            SortKey::Length => "length",
            SortKey::Duration => "duration",
            SortKey::Success => "success",
            SortKey::Source => "source",
        }
    }
}

/// What a text prompt is asking for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Prompt {
    Text,
    Tag,
    Length,
    KeyName,
}

impl Prompt {
    fn label(self) -> &'static str {
        match self {
            Prompt::Text => "search",
            Prompt::Tag => "tag filter (empty clears)",
            Prompt::Length => "length range MIN-MAX (either side optional)",
            Prompt::KeyName => "filter key name",
        }
    }
}

/// A charted signal: one series of (step, value) per component.
struct Series {
    demo: String,
    signal: usize,
    lines: Vec<Vec<(f64, f64)>>,
    note: Option<String>,
}

/// The TUI state, independent of the terminal (tests drive it directly).
pub(crate) struct App {
    ds: Dataset,
    view: Vec<usize>,
    sel: usize,
    offset: usize,
    sort: SortKey,
    desc: bool,
    success_only: bool,
    len_min: Option<u64>,
    len_max: Option<u64>,
    tag: Option<String>,
    text: String,
    prompt: Option<(Prompt, String)>,
    signal: usize,
    series: Option<Series>,
    status: String,
    quit: bool,
    last_check: Instant,
}

impl App {
    /// Opens a dataset.
    pub(crate) fn open(path: &Path) -> anyhow::Result<Self> {
        let ds = Dataset::open(path)?;
        let mut app = Self {
            ds,
            view: Vec::new(),
            sel: 0,
            offset: 0,
            sort: SortKey::Index,
            desc: false,
            success_only: false,
            len_min: None,
            len_max: None,
            tag: None,
            text: String::new(),
            prompt: None,
            signal: 0,
            series: None,
            status: String::new(),
            quit: false,
            last_check: Instant::now(),
        };
        app.rebuild(None);
        app.status = format!("{} episodes", app.ds.demos().len());
        Ok(app)
    }

    /// Simulated duration of episode `d` (s), at the dataset's control rate.
    fn sim_seconds(&self, d: &DemoInfo) -> f64 {
        sim_seconds(d.num_samples, self.ds.env_args().env_kwargs.control_rate_hz)
    }

    fn passes(&self, d: &DemoInfo) -> bool {
        if self.success_only && !d.meta.success {
            return false;
        }
        if self.len_min.is_some_and(|m| d.num_samples < m)
            || self.len_max.is_some_and(|m| d.num_samples > m)
        {
            return false;
        }
        if let Some(t) = &self.tag {
            if !d.meta.tags.contains(t) {
                return false;
            }
        }
        if !self.text.is_empty() {
            let q = self.text.to_lowercase();
            let hay = format!(
                "{} {} {} {}",
                d.name,
                d.meta.source,
                d.meta.operator,
                d.meta.tags.join(" ")
            )
            .to_lowercase();
            if !hay.contains(&q) {
                return false;
            }
        }
        true
    }

    /// Recomputes the visible rows, keeping the selection on `keep` (or the current demo).
    fn rebuild(&mut self, keep: Option<String>) {
        let keep = keep.or_else(|| self.selected().map(|d| d.name.clone()));
        let demos = self.ds.demos();
        let mut view: Vec<usize> = (0..demos.len())
            .filter(|&i| self.passes(&demos[i]))
            .collect();
        let key = self.sort;
        let rate = self.ds.env_args().env_kwargs.control_rate_hz;
        view.sort_by(|&a, &b| {
            let (x, y) = (&demos[a], &demos[b]);
            let o = match key {
                SortKey::Index => x.index.cmp(&y.index),
                SortKey::Length => x.num_samples.cmp(&y.num_samples),
                SortKey::Duration => {
                    sim_seconds(x.num_samples, rate).total_cmp(&sim_seconds(y.num_samples, rate))
                }
                SortKey::Success => x.meta.success.cmp(&y.meta.success),
                SortKey::Source => x.meta.source.cmp(&y.meta.source),
            };
            o.then(x.index.cmp(&y.index))
        });
        if self.desc {
            view.reverse();
        }
        self.view = view;
        self.sel = keep
            .and_then(|k| self.view.iter().position(|&i| demos[i].name == k))
            .unwrap_or(0)
            .min(self.view.len().saturating_sub(1));
    }

    fn selected(&self) -> Option<&DemoInfo> {
        self.view
            .get(self.sel)
            .and_then(|&i| self.ds.demos().get(i))
    }

    /// Names of the visible episodes that are not excluded, sorted by index.
    fn visible_kept(&self) -> Vec<String> {
        let demos = self.ds.demos();
        let mut v: Vec<&DemoInfo> = self
            .view
            .iter()
            .map(|&i| &demos[i])
            .filter(|d| !d.meta.tags.iter().any(|t| t == EXCLUDED))
            .collect();
        v.sort_by_key(|d| d.index);
        v.into_iter().map(|d| d.name.clone()).collect()
    }

    /// Re-reads the file (after our own edit or a recorder's append).
    fn reload(&mut self) {
        match self.ds.reopen() {
            Ok(ds) => {
                let before = self.ds.demos().len();
                self.ds = ds;
                self.series = None;
                self.rebuild(None);
                let after = self.ds.demos().len();
                if after > before {
                    self.status = format!("{} new episodes ({after} total)", after - before);
                }
            }
            Err(e) => self.status = format!("reload failed: {e}"),
        }
    }

    /// Reloads if the file on disk was replaced; called periodically.
    pub(crate) fn tick(&mut self) {
        if self.last_check.elapsed() >= Duration::from_millis(500) {
            self.last_check = Instant::now();
            if self.ds.changed_on_disk() {
                self.reload();
            }
        }
    }

    /// Handles one key press.
    pub(crate) fn on_key(&mut self, key: KeyEvent) {
        if key.kind != KeyEventKind::Press {
            return;
        }
        if let Some((kind, mut buf)) = self.prompt.take() {
            match key.code {
                KeyCode::Esc => {
                    if kind == Prompt::Text {
                        self.text.clear();
                        self.rebuild(None);
                    }
                }
                KeyCode::Enter => self.finish_prompt(kind, buf),
                KeyCode::Backspace => {
                    buf.pop();
                    self.live(kind, &buf);
                    self.prompt = Some((kind, buf));
                }
                KeyCode::Char(c) => {
                    buf.push(c);
                    self.live(kind, &buf);
                    self.prompt = Some((kind, buf));
                }
                _ => self.prompt = Some((kind, buf)),
            }
            return;
        }
        let page = 10;
        match key.code {
            KeyCode::Char('q') | KeyCode::Esc => self.quit = true,
            KeyCode::Char('c') if key.modifiers.contains(KeyModifiers::CONTROL) => self.quit = true,
            KeyCode::Down | KeyCode::Char('j') => self.move_sel(1),
            KeyCode::Up | KeyCode::Char('k') => self.move_sel(-1),
            KeyCode::PageDown => self.move_sel(page),
            KeyCode::PageUp => self.move_sel(-page),
            KeyCode::Home | KeyCode::Char('g') => self.sel = 0,
            KeyCode::End | KeyCode::Char('G') => self.sel = self.view.len().saturating_sub(1),
            KeyCode::Char('o') => {
                self.sort = self.sort.next();
                self.rebuild(None);
            }
            KeyCode::Char('O') => {
                self.desc = !self.desc;
                self.rebuild(None);
            }
            KeyCode::Char('f') => {
                self.success_only = !self.success_only;
                self.rebuild(None);
            }
            KeyCode::Char('/') => self.prompt = Some((Prompt::Text, self.text.clone())),
            KeyCode::Char('t') => self.prompt = Some((Prompt::Tag, String::new())),
            KeyCode::Char('l') => self.prompt = Some((Prompt::Length, String::new())),
            KeyCode::Char('w') => self.prompt = Some((Prompt::KeyName, String::new())),
            KeyCode::Char('x') => self.toggle_excluded(),
            KeyCode::Char('p') => self.split(),
            KeyCode::Char('c') | KeyCode::Right => {
                self.signal = (self.signal + 1) % SIGNALS.len();
            }
            KeyCode::Char('C') | KeyCode::Left => {
                self.signal = (self.signal + SIGNALS.len() - 1) % SIGNALS.len();
            }
            KeyCode::Char('r') => self.reload(),
            _ => {}
        }
    }

    fn move_sel(&mut self, d: isize) {
        let n = self.view.len();
        if n == 0 {
            return;
        }
        self.sel = (self.sel as isize + d).clamp(0, n as isize - 1) as usize;
    }

    /// Applies a prompt while typing (live filtering).
    fn live(&mut self, kind: Prompt, buf: &str) {
        if kind == Prompt::Text {
            self.text = buf.to_string();
            self.rebuild(None);
        }
    }

    fn finish_prompt(&mut self, kind: Prompt, buf: String) {
        let buf = buf.trim().to_string();
        match kind {
            Prompt::Text => {
                self.text = buf;
                self.rebuild(None);
            }
            Prompt::Tag => {
                self.tag = (!buf.is_empty()).then_some(buf);
                self.rebuild(None);
            }
            Prompt::Length => {
                let (a, b) = buf.split_once('-').unwrap_or((buf.as_str(), buf.as_str()));
                let parse = |s: &str| -> Result<Option<u64>, std::num::ParseIntError> {
                    let s = s.trim();
                    if s.is_empty() {
                        Ok(None)
                    } else {
                        s.parse().map(Some)
                    }
                };
                match (parse(a), parse(b)) {
                    (Ok(lo), Ok(hi)) => {
                        self.len_min = lo;
                        self.len_max = hi;
                        self.rebuild(None);
                    }
                    _ => self.status = format!("bad length range {buf:?}"),
                }
            }
            Prompt::KeyName => {
                let names = self.visible_kept();
                match curation::write_mask(self.ds.path(), &buf, &names) {
                    Ok(()) => {
                        self.status = format!("wrote mask/{buf} ({} episodes)", names.len());
                        self.reload();
                    }
                    Err(e) => self.status = format!("error: {e}"),
                }
            }
        }
    }

    fn toggle_excluded(&mut self) {
        let Some(d) = self.selected().cloned() else {
            return;
        };
        let has = d.meta.tags.iter().any(|t| t == EXCLUDED);
        let (add, remove) = if has {
            (vec![], vec![EXCLUDED.to_string()])
        } else {
            (vec![EXCLUDED.to_string()], vec![])
        };
        match curation::tag(self.ds.path(), d.index, &add, &remove) {
            Ok(_) => {
                self.status = format!("{} {}", d.name, if has { "included" } else { "excluded" });
                self.reload();
            }
            Err(e) => self.status = format!("error: {e}"),
        }
    }

    fn split(&mut self) {
        let names = self.visible_kept();
        let r = curation::choose_split(&names, 0.2, 0).and_then(|(train, valid)| {
            let (nt, nv) = (train.len(), valid.len());
            curation::write_masks(
                self.ds.path(),
                &[("train".to_string(), train), ("valid".to_string(), valid)],
            )
            .map(|()| (nt, nv))
        });
        match r {
            Ok((nt, nv)) => {
                self.status = format!("split: mask/train {nt}, mask/valid {nv}");
                self.reload();
            }
            Err(e) => self.status = format!("error: {e}"),
        }
    }

    /// Loads the chosen signal of the selected demo, if not cached.
    fn load_series(&mut self) {
        let Some(d) = self.selected().cloned() else {
            self.series = None;
            return;
        };
        if self
            .series
            .as_ref()
            .is_some_and(|s| s.demo == d.name && s.signal == self.signal)
        {
            return;
        }
        let a = self.ds.env_args().env_kwargs.action_layout.len();
        let cols = |m: &dexbridge_datasets::Matrix, range: std::ops::Range<usize>| {
            range
                .filter(|&j| j < m.cols)
                .map(|j| {
                    m.column(j)
                        .into_iter()
                        .enumerate()
                        .map(|(t, v)| (t as f64, v as f64))
                        .collect::<Vec<_>>()
                })
                .collect::<Vec<_>>()
        };
        let r = match self.signal {
            0 => self
                .ds
                .read_key(&d.name, "actions_raw")
                .map(|m| cols(&m, 0..a.min(6))),
            1 => self
                .ds
                .read_key(&d.name, "actions_raw")
                .map(|m| cols(&m, 6..a)),
            2 => self
                .ds
                .read_key(&d.name, "obs/object_pos")
                .map(|m| cols(&m, 2..3)),
            3 => self.ds.read_key(&d.name, "rewards").map(|m| cols(&m, 0..1)),
            _ => self.ds.read_u8(&d.name, "tracking_stale").map(|v| {
                vec![v
                    .iter()
                    .enumerate()
                    .map(|(t, x)| (t as f64, *x as f64))
                    .collect()]
            }),
        };
        self.series = Some(match r {
            Ok(lines) => Series {
                demo: d.name.clone(),
                signal: self.signal,
                note: lines.is_empty().then(|| "no data".to_string()),
                lines,
            },
            Err(e) => Series {
                demo: d.name.clone(),
                signal: self.signal,
                lines: Vec::new(),
                note: Some(e.to_string()),
            },
        });
    }

    /// Whether the user asked to quit.
    pub(crate) fn should_quit(&self) -> bool {
        self.quit
    }
}

const PALETTE: [Color; 8] = [
    Color::Cyan,
    Color::Yellow,
    Color::Green,
    Color::Magenta,
    Color::Red,
    Color::Blue,
    Color::LightCyan,
    Color::LightYellow,
];

/// Draws the whole screen.
pub(crate) fn draw(f: &mut Frame, app: &mut App) {
    let outer = Layout::default()
        .direction(Direction::Vertical)
        .constraints([
            Constraint::Min(5),
            Constraint::Length(1),
            Constraint::Length(2),
        ])
        .split(f.area());
    let panes = Layout::default()
        .direction(Direction::Horizontal)
        .constraints([Constraint::Percentage(50), Constraint::Percentage(50)])
        .split(outer[0]);
    draw_list(f, app, panes[0]);
    draw_detail(f, app, panes[1]);
    let status = match &app.prompt {
        Some((kind, buf)) => Line::from(vec![
            Span::styled(
                format!("{}: ", kind.label()),
                Style::default().fg(Color::Yellow),
            ),
            Span::raw(buf.clone()),
            Span::raw("_"),
        ]),
        None => Line::from(app.status.clone()),
    };
    f.render_widget(Paragraph::new(status), outer[1]);
    let help = "j/k move  o sort  O reverse  f success-only  / search  t tag  l length  \
                c chart  x mark excluded  w write filter key  p split train/valid  r reload  q quit";
    f.render_widget(
        Paragraph::new(help)
            .style(Style::default().fg(Color::Black).bg(Color::Gray))
            .wrap(ratatui::widgets::Wrap { trim: true }),
        outer[2],
    );
}

fn draw_list(f: &mut Frame, app: &mut App, area: Rect) {
    let mut filters = Vec::new();
    if app.success_only {
        filters.push("success".to_string());
    }
    if app.len_min.is_some() || app.len_max.is_some() {
        filters.push(format!(
            "len {}-{}",
            app.len_min.map(|v| v.to_string()).unwrap_or_default(),
            app.len_max.map(|v| v.to_string()).unwrap_or_default()
        ));
    }
    if let Some(t) = &app.tag {
        filters.push(format!("tag {t}"));
    }
    if !app.text.is_empty() {
        filters.push(format!("\"{}\"", app.text));
    }
    let title = format!(
        " {} of {} episodes | sort {}{} {}",
        app.view.len(),
        app.ds.demos().len(),
        app.sort.name(),
        if app.desc { " desc" } else { "" },
        if filters.is_empty() {
            String::new()
        } else {
            format!("| {} ", filters.join(", "))
        }
    );
    let height = area.height.saturating_sub(3) as usize;
    if app.sel < app.offset {
        app.offset = app.sel;
    } else if height > 0 && app.sel >= app.offset + height {
        app.offset = app.sel + 1 - height;
    }
    let demos = app.ds.demos();
    let rows: Vec<Row> = app
        .view
        .iter()
        .enumerate()
        .skip(app.offset)
        .take(height.max(1))
        .map(|(pos, &i)| {
            let d = &demos[i];
            let excluded = d.meta.tags.iter().any(|t| t == EXCLUDED);
            let mut style = Style::default();
            if excluded {
                style = style
                    .fg(Color::DarkGray)
                    .add_modifier(Modifier::CROSSED_OUT);
            }
            if pos == app.sel {
                style = style.bg(Color::Blue).fg(Color::White);
            }
            Row::new(vec![
                Cell::from(format!(
                    "{}{}",
                    if pos == app.sel { ">" } else { " " },
                    d.index
                )),
                Cell::from(if d.meta.success { "yes" } else { "no" }),
                Cell::from(d.num_samples.to_string()),
                Cell::from(format!("{:.1}", app.sim_seconds(d))),
                Cell::from(d.meta.source.to_string()),
                Cell::from(d.meta.tags.join(",")),
            ])
            .style(style)
        })
        .collect();
    let table = Table::new(
        rows,
        [
            Constraint::Length(7),
            Constraint::Length(4),
            Constraint::Length(6),
            Constraint::Length(7),
            Constraint::Length(9),
            Constraint::Min(6),
        ],
    )
    .header(
        Row::new(vec!["demo", "ok", "len", "sim s", "source", "tags"])
            .style(Style::default().add_modifier(Modifier::BOLD)),
    )
    .block(Block::default().borders(Borders::ALL).title(title));
    f.render_widget(table, area);
}

fn draw_detail(f: &mut Frame, app: &mut App, area: Rect) {
    app.load_series();
    let parts = Layout::default()
        .direction(Direction::Vertical)
        .constraints([Constraint::Length(6), Constraint::Min(3)])
        .split(area);
    let Some(d) = app.selected().cloned() else {
        f.render_widget(
            Paragraph::new("no episodes match").block(Block::default().borders(Borders::ALL)),
            area,
        );
        return;
    };
    let masks: Vec<String> = app
        .ds
        .masks()
        .iter()
        .filter(|(_, v)| v.contains(&d.name))
        .map(|(k, _)| k.clone())
        .collect();
    let meta = vec![
        Line::from(format!(
            "{}  success {}  {} steps  {:.1} s simulated ({:.1} s wall)  source {}",
            d.name,
            d.meta.success,
            d.num_samples,
            app.sim_seconds(&d),
            d.meta.duration_s,
            d.meta.source
        )),
        Line::from(format!(
            "seed {}  operator {}  created {}",
            d.meta.seed, d.meta.operator, d.meta.created
        )),
        Line::from(format!("tags [{}]", d.meta.tags.join(", "))),
        Line::from(format!("filter keys [{}]", masks.join(", "))),
    ];
    f.render_widget(
        Paragraph::new(meta).block(Block::default().borders(Borders::ALL).title(" episode ")),
        parts[0],
    );
    let title = format!(" {} (c: next signal) ", SIGNALS[app.signal]);
    let block = Block::default().borders(Borders::ALL).title(title);
    let Some(s) = &app.series else {
        f.render_widget(block, parts[1]);
        return;
    };
    if let Some(note) = &s.note {
        f.render_widget(Paragraph::new(note.clone()).block(block), parts[1]);
        return;
    }
    let (mut lo, mut hi, mut tmax) = (f64::INFINITY, f64::NEG_INFINITY, 1.0f64);
    for l in &s.lines {
        for &(t, v) in l {
            lo = lo.min(v);
            hi = hi.max(v);
            tmax = tmax.max(t);
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        hi = lo + 1.0;
    }
    let datasets: Vec<ratatui::widgets::Dataset> = s
        .lines
        .iter()
        .enumerate()
        .map(|(i, l)| {
            ratatui::widgets::Dataset::default()
                .marker(Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::default().fg(PALETTE[i % PALETTE.len()]))
                .data(l)
        })
        .collect();
    let chart = Chart::new(datasets)
        .block(block)
        .x_axis(
            Axis::default()
                .title("step")
                .bounds([0.0, tmax])
                .labels(vec![Span::raw("0"), Span::raw(format!("{tmax:.0}"))]),
        )
        .y_axis(Axis::default().bounds([lo, hi]).labels(vec![
            Span::raw(format!("{lo:.2}")),
            Span::raw(format!("{hi:.2}")),
        ]));
    f.render_widget(chart, parts[1]);
}

/// Runs the TUI in the real terminal until the user quits.
pub fn run(path: &Path) -> anyhow::Result<()> {
    let mut app = App::open(path)?;
    let mut terminal = ratatui::try_init().context("initialise the terminal")?;
    let result = (|| -> anyhow::Result<()> {
        while !app.should_quit() {
            terminal.draw(|f| draw(f, &mut app))?;
            if event::poll(Duration::from_millis(250))? {
                if let Event::Key(k) = event::read()? {
                    app.on_key(k);
                }
            }
            app.tick();
        }
        Ok(())
    })();
    ratatui::try_restore().context("restore the terminal")?;
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexbridge_datasets::{synthetic, Recorder, Source};
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;

    fn dataset(n: u64) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.h5");
        let mut r = Recorder::create(&p, synthetic::env_args()).unwrap();
        for i in 0..n {
            let src = if i % 2 == 0 {
                Source::Teleop
            } else {
                Source::Policy
            };
            r.append(&synthetic::episode(i, 30 + 10 * i as usize, src))
                .unwrap();
        }
        (dir, p)
    }

    fn screen(t: &Terminal<TestBackend>) -> String {
        let b = t.backend().buffer();
        let w = b.area.width as usize;
        b.content
            .chunks(w)
            .map(|row| row.iter().map(|c| c.symbol()).collect::<String>())
            .collect::<Vec<_>>()
            .join("\n")
    }

    fn key(app: &mut App, c: KeyCode) {
        app.on_key(KeyEvent::new(c, KeyModifiers::NONE));
    }

    fn typ(app: &mut App, s: &str) {
        for c in s.chars() {
            key(app, KeyCode::Char(c));
        }
    }

    fn render(t: &mut Terminal<TestBackend>, app: &mut App) -> String {
        t.draw(|f| draw(f, app)).unwrap();
        screen(t)
    }

    #[test]
    fn tui_lists_filters_and_sorts() {
        let (_d, p) = dataset(6);
        let mut app = App::open(&p).unwrap();
        let mut t = Terminal::new(TestBackend::new(140, 40)).unwrap();
        let s = render(&mut t, &mut app);
        assert!(s.contains("6 of 6 episodes"), "{s}");
        assert!(s.contains("demo_0"), "{s}");
        assert!(s.contains("arm joint targets"), "{s}");
        assert!(s.contains("q quit"), "{s}");
        let n_success = app.ds.demos().iter().filter(|d| d.meta.success).count();
        key(&mut app, KeyCode::Char('f'));
        let s = render(&mut t, &mut app);
        assert!(s.contains(&format!("{n_success} of 6 episodes")), "{s}");
        key(&mut app, KeyCode::Char('f'));
        key(&mut app, KeyCode::Char('/'));
        typ(&mut app, "polic");
        let s = render(&mut t, &mut app);
        assert!(s.contains("3 of 6 episodes"), "{s}");
        assert!(s.contains("search: polic_"), "{s}");
        key(&mut app, KeyCode::Esc);
        key(&mut app, KeyCode::Char('l'));
        typ(&mut app, "50-70");
        key(&mut app, KeyCode::Enter);
        let s = render(&mut t, &mut app);
        assert!(s.contains("3 of 6 episodes"), "{s}");
        assert!(s.contains("len 50-70"), "{s}");
        key(&mut app, KeyCode::Char('l'));
        key(&mut app, KeyCode::Enter);
        key(&mut app, KeyCode::Char('o'));
        key(&mut app, KeyCode::Char('O'));
        let s = render(&mut t, &mut app);
        assert!(s.contains("sort length desc"), "{s}");
        let (long, short) = (
            s.find(" 80     0.8").unwrap(),
            s.find(" 30     0.3").unwrap(),
        );
        assert!(long < short, "longest first: {s}");
        assert!(s.contains(">2"), "selection kept on demo_2: {s}");
        for _ in 0..4 {
            key(&mut app, KeyCode::Char('c'));
            let s = render(&mut t, &mut app);
            assert!(!s.contains("error"), "{s}");
        }
        assert!(render(&mut t, &mut app).contains("tracking staleness"));
        key(&mut app, KeyCode::Char('q'));
        assert!(app.should_quit());
    }

    #[test]
    fn tui_shows_simulated_duration_not_the_wall_time_of_a_fast_recording() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fast.h5");
        let mut r = Recorder::create(&p, synthetic::env_args()).unwrap();
        let mut ep = synthetic::episode(0, 256, Source::Teleop);
        // A `--fast` recording: 256 steps of 10 ms in 0.2 s of wall time.
        if let Some(m) = ep.meta.as_mut() {
            m.duration_s = 0.2;
        }
        r.append(&ep).unwrap();
        drop(r);
        let mut app = App::open(&p).unwrap();
        let mut t = Terminal::new(TestBackend::new(140, 40)).unwrap();
        let s = render(&mut t, &mut app);
        assert!(s.contains("sim s"), "{s}");
        assert!(
            s.contains(" 256    2.6 "),
            "list shows 2.56 s simulated: {s}"
        );
        assert!(s.contains("2.6 s simulated (0.2 s wall)"), "{s}");
        assert_eq!(sim_seconds(256, 0.0), 2.56, "no rate recorded: 10 ms steps");
    }

    #[test]
    fn tui_marks_and_writes_filter_key_and_split() {
        let (_d, p) = dataset(6);
        let mut app = App::open(&p).unwrap();
        let mut t = Terminal::new(TestBackend::new(140, 40)).unwrap();
        key(&mut app, KeyCode::Down);
        key(&mut app, KeyCode::Char('x'));
        let s = render(&mut t, &mut app);
        assert!(s.contains("demo_1 excluded"), "{s}");
        assert!(s.contains("tags [excluded]"), "{s}");
        assert_eq!(
            Dataset::open(&p).unwrap().find("demo_1").unwrap().meta.tags,
            vec![EXCLUDED]
        );
        key(&mut app, KeyCode::Char('w'));
        typ(&mut app, "kept");
        key(&mut app, KeyCode::Enter);
        let s = render(&mut t, &mut app);
        assert!(s.contains("wrote mask/kept (5 episodes)"), "{s}");
        let ds = Dataset::open(&p).unwrap();
        assert_eq!(ds.mask("kept").unwrap().len(), 5);
        assert!(!ds.mask("kept").unwrap().contains(&"demo_1".to_string()));
        key(&mut app, KeyCode::Char('p'));
        let s = render(&mut t, &mut app);
        assert!(s.contains("split: mask/train 4, mask/valid 1"), "{s}");
        // Unmark.
        key(&mut app, KeyCode::Char('x'));
        let s = render(&mut t, &mut app);
        assert!(s.contains("demo_1 included"), "{s}");
        assert!(Dataset::open(&p)
            .unwrap()
            .find("demo_1")
            .unwrap()
            .meta
            .tags
            .is_empty());
    }

    /// Opens a 10,000-episode dataset and draws the first screen; the
    /// budget is 2 s. Ignored by default (building the file takes a while):
    /// `cargo test --release --bin dexbridge tui_opens_10k -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn tui_opens_10k_episodes_fast() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big.h5");
        let mut r = Recorder::create(&p, synthetic::env_args()).unwrap();
        let eps: Vec<_> = (0..10_000)
            .map(|i| synthetic::episode(i, 5, Source::Policy))
            .collect();
        let t = Instant::now();
        r.append_batch(&eps).unwrap();
        eprintln!(
            "built 10,000 episodes in {:.1} s",
            t.elapsed().as_secs_f64()
        );
        drop(r);
        let t = Instant::now();
        let mut app = App::open(&p).unwrap();
        let mut term = Terminal::new(TestBackend::new(160, 50)).unwrap();
        let s = render(&mut term, &mut app);
        let dt = t.elapsed().as_secs_f64();
        eprintln!("TUI open + first frame of 10,000 episodes: {:.3} s", dt);
        assert!(s.contains("10000 of 10000 episodes"), "{s}");
        let t = Instant::now();
        key(&mut app, KeyCode::Char('f'));
        key(&mut app, KeyCode::Char('o'));
        key(&mut app, KeyCode::End);
        render(&mut term, &mut app);
        eprintln!(
            "filter + sort + jump + redraw: {:.3} s",
            t.elapsed().as_secs_f64()
        );
        assert!(dt < 2.0, "took {dt:.2} s");
    }

    #[test]
    fn tui_refreshes_when_recording_appends() {
        let (_d, p) = dataset(2);
        let mut app = App::open(&p).unwrap();
        let mut t = Terminal::new(TestBackend::new(140, 40)).unwrap();
        assert!(render(&mut t, &mut app).contains("2 of 2 episodes"));
        let mut r = Recorder::open(&p).unwrap();
        r.append(&synthetic::episode(7, 40, Source::Teleop))
            .unwrap();
        drop(r);
        app.last_check = Instant::now() - Duration::from_secs(1);
        app.tick();
        let s = render(&mut t, &mut app);
        assert!(s.contains("3 of 3 episodes"), "{s}");
        assert!(s.contains("1 new episodes"), "{s}");
    }
}
