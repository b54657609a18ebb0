//! The operator console: while a live session runs in a terminal, one
//! screen, redrawn every [`REFRESH`], shows the session's
//! [`super::live::LiveStatus`] (episode, elapsed time, successes, tracking
//! rate and drops by reason, safety state, wrist calibration, loop jitter
//! and frame-to-command latency over the last second), and keys become
//! [`SessionControl`] requests: `c` re-calibrate the wrist, `r` restart the
//! episode, space pause or resume, `q` (or Ctrl-C) end the session. Log
//! lines written meanwhile go to the console, not over it ([`LogWriter`]),
//! and are printed to standard error once it closes.

use std::collections::VecDeque;
use std::io::{self, IsTerminal, Write};
use std::sync::atomic::Ordering;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use dexbridge_bridge::clock::now_ns;
use dexbridge_bridge::safety::GateState;
use dexbridge_bridge::tracking::DropKind;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Paragraph};
use ratatui::{DefaultTerminal, Frame};

use super::live::{LiveSnapshot, DROP_KINDS};
use super::{SessionConfig, SessionControl};

/// How often the screen is redrawn (12.5 Hz).
pub const REFRESH: Duration = Duration::from_millis(80);
/// The window of the tracking rate and of the latency percentiles.
pub const WINDOW: Duration = Duration::from_secs(1);
/// Log lines kept while a console runs (the oldest go past this).
const LOG_LINES_KEPT: usize = 1000;
/// Log lines the console shows.
const LOG_LINES_SHOWN: usize = 4;
/// Width of the labels' column.
const LABEL_WIDTH: usize = 16;

/// Whether a console can run: standard input and output are terminals.
pub fn on_a_terminal() -> bool {
    io::stdin().is_terminal() && io::stdout().is_terminal()
}

/// Runs `session` on its own thread while the console shows its live
/// status and takes its keys; once the session ended, restores the terminal
/// and prints the log lines of the meantime to standard error. When the
/// terminal cannot be set up the session runs without a console.
pub fn run<T: Send>(
    cfg: &SessionConfig,
    control: &SessionControl,
    session: impl FnOnce() -> T + Send,
) -> Result<T> {
    let mut terminal = match ratatui::try_init() {
        Ok(t) => t,
        Err(e) => {
            tracing::warn!("no operator console ({e}); the session runs without one");
            return Ok(session());
        }
    };
    start_capturing_logs();
    let mut console = Console::new(cfg, control);
    let (shown, joined) = std::thread::scope(|s| {
        let handle = s.spawn(session);
        let shown = console.show(&mut terminal, || handle.is_finished());
        if shown.is_err() {
            // The session must end for the scope to.
            control.stop.store(true, Ordering::Relaxed);
        }
        (shown, handle.join())
    });
    let restored = ratatui::try_restore();
    print_captured_logs();
    restored.context("restoring the terminal")?;
    shown.context("operator console")?;
    joined.map_err(|_| anyhow!("the session's thread panicked"))
}

/// What a key asks of the console itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyOutcome {
    /// Nothing more: the key became a request, or meant nothing.
    Handled,
    /// Ctrl-C while the session was already stopping: leave now.
    Abort,
}

/// The console's state apart from the terminal (tests draw it on a test
/// backend).
pub struct Console<'a> {
    cfg: &'a SessionConfig,
    control: &'a SessionControl,
    started: Instant,
    /// Frames accepted by moment, over the last [`WINDOW`] (the tracking rate).
    frames: VecDeque<(Instant, u64)>,
    /// What the newest key did.
    status: String,
    /// The re-calibrations taken when the operator asked for one, until
    /// another is taken.
    recalibration_asked_at: Option<u64>,
}

impl<'a> Console<'a> {
    /// A console for the session `cfg` run with `control`, its clock started now.
    pub fn new(cfg: &'a SessionConfig, control: &'a SessionControl) -> Self {
        Console {
            cfg,
            control,
            started: Instant::now(),
            frames: VecDeque::new(),
            status: String::new(),
            recalibration_asked_at: None,
        }
    }

    /// Redraws the screen and takes keys until `done` says the session ended.
    fn show(&mut self, terminal: &mut DefaultTerminal, done: impl Fn() -> bool) -> Result<()> {
        while !done() {
            let snapshot = self.control.live.snapshot(now_ns(), WINDOW);
            self.observe(&snapshot, Instant::now());
            let logs = recent_logs(LOG_LINES_SHOWN);
            terminal.draw(|f| self.draw(f, &snapshot, &logs))?;
            let next = Instant::now() + REFRESH;
            while let Some(left) = next.checked_duration_since(Instant::now()) {
                if !event::poll(left)? {
                    break;
                }
                if let Event::Key(k) = event::read()? {
                    if self.on_key(k) == KeyOutcome::Abort {
                        abort();
                    }
                }
            }
        }
        Ok(())
    }

    /// Takes a snapshot at `now`: its frame count for the tracking rate,
    /// and whether the re-calibration asked for was taken.
    pub fn observe(&mut self, snapshot: &LiveSnapshot, now: Instant) {
        if let Some(before) = self.recalibration_asked_at {
            if snapshot.recalibrations > before {
                self.recalibration_asked_at = None;
                self.status = "re-calibrated: the hand maps to where the robot was".into();
            }
        }
        self.frames.push_back((now, snapshot.frames_accepted));
        // Keep one sample at or before the window's start, for a full span.
        while self
            .frames
            .get(1)
            .is_some_and(|(t, _)| now.duration_since(*t) >= WINDOW)
        {
            self.frames.pop_front();
        }
    }

    /// Frames accepted per second over the last [`WINDOW`] (`None` over
    /// less than a fifth of it).
    fn tracking_rate_hz(&self) -> Option<f64> {
        let ((t0, n0), (t1, n1)) = (self.frames.front()?, self.frames.back()?);
        let span = t1.duration_since(*t0).as_secs_f64();
        (span >= WINDOW.as_secs_f64() / 5.0).then(|| n1.saturating_sub(*n0) as f64 / span)
    }

    /// Turns a key press into a request to the session.
    pub fn on_key(&mut self, key: KeyEvent) -> KeyOutcome {
        if key.kind != KeyEventKind::Press {
            return KeyOutcome::Handled;
        }
        let c = self.control;
        let ctrl_c =
            key.code == KeyCode::Char('c') && key.modifiers.contains(KeyModifiers::CONTROL);
        if ctrl_c || key.code == KeyCode::Char('q') {
            if c.stop.swap(true, Ordering::Relaxed) && ctrl_c {
                return KeyOutcome::Abort;
            }
            self.status =
                "stopping: the episode in progress is discarded (Ctrl-C again to abort)".into();
            return KeyOutcome::Handled;
        }
        match key.code {
            KeyCode::Char('c') => {
                c.recalibrate.store(true, Ordering::Relaxed);
                self.recalibration_asked_at = Some(c.live.recalibrations());
                self.status =
                    "re-calibrating on the next live frame: hand still, where the robot is".into();
            }
            KeyCode::Char('r') => {
                c.restart_episode.store(true, Ordering::Relaxed);
                self.status = "restarting the episode (this one is not recorded)".into();
            }
            KeyCode::Char(' ') => {
                let paused = !c.pause.load(Ordering::Relaxed);
                c.pause.store(paused, Ordering::Relaxed);
                self.status = match paused {
                    true => "paused: the robot holds; space resumes".into(),
                    false => "resumed: the robot follows again".into(),
                };
            }
            _ => {}
        }
        KeyOutcome::Handled
    }

    /// Draws the screen: the status, the newest key's effect, `logs`, the keys.
    pub fn draw(&self, f: &mut Frame, s: &LiveSnapshot, logs: &[String]) {
        let lines = self.status_lines(s);
        let [status, message, log, keys, _] = Layout::vertical([
            Constraint::Length(lines.len() as u16 + 2),
            Constraint::Length(1),
            Constraint::Length(LOG_LINES_SHOWN as u16 + 2),
            Constraint::Length(1),
            Constraint::Min(0),
        ])
        .areas(f.area());
        let title = format!(
            " dexbridge teleop: {} via {} ",
            self.cfg.spec.kind.name(),
            self.cfg.source.operator_name()
        );
        let rows = Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(title));
        f.render_widget(rows, status);
        f.render_widget(
            Paragraph::new(format!(" {}", self.status)).style(Style::default().fg(Color::Yellow)),
            message,
        );
        let log_lines: Vec<Line> = logs.iter().map(|l| Line::raw(l.as_str())).collect();
        f.render_widget(
            Paragraph::new(log_lines).block(Block::default().borders(Borders::ALL).title(" log ")),
            log,
        );
        f.render_widget(
            Paragraph::new(
                " c recalibrate   r restart episode   space pause/resume   q end session",
            )
            .style(Style::default().add_modifier(Modifier::REVERSED)),
            keys,
        );
    }

    /// The status rows, one per field.
    fn status_lines(&self, s: &LiveSnapshot) -> Vec<Line<'static>> {
        let paused = self.control.pause.load(Ordering::Relaxed);
        let row = |label: &str, value: String| {
            Line::from(vec![
                Span::styled(
                    format!(" {label:<w$}", w = LABEL_WIDTH),
                    Style::default().add_modifier(Modifier::BOLD),
                ),
                Span::raw(value),
            ])
        };
        let n = self.cfg.episodes as u64;
        let episode = match s.started {
            false => "starting (waiting for the stages)".into(),
            true => format!(
                "{}/{n}   step {} ({:.2} s)   restarts {}",
                (s.episode + 1).min(n),
                s.episode_steps,
                s.episode_steps as f64 * crate::sim::CONTROL_DT as f64,
                s.restarts
            ),
        };
        let elapsed = self.started.elapsed().as_secs_f64();
        let tracking = match self.tracking_rate_hz() {
            Some(hz) => format!("{hz:.1} Hz   {}", drops_text(&s.drops)),
            None => format!("- Hz   {}", drops_text(&s.drops)),
        };
        let safety = match (s.safety, paused) {
            (None, _) => "-".to_string(),
            (Some(GateState::Holding), true) => "held (paused)".into(),
            (Some(GateState::Holding), false) => "held".into(),
            (Some(GateState::Following), _) => "following".into(),
            (Some(GateState::Recovering), _) => "recovering".into(),
        };
        let wrist = match (
            s.calibrated,
            self.control.recalibrate.load(Ordering::Relaxed),
        ) {
            (false, _) => "waiting for a still hand",
            (true, true) => "re-calibrating on the next live frame",
            (true, false) => "calibrated",
        };
        let view = match (&self.cfg.view, s.view_port) {
            (None, _) => "off".to_string(),
            (Some(addr), Some(port)) => format!(
                "ws://{}:{port}   (Foxglove: Open connection → Foxglove WebSocket)",
                addr.host
            ),
            (Some(_), None) if s.view_failed => "could not start (see the log)".into(),
            (Some(_), None) => "starting".into(),
        };
        let us = |v: Option<u64>| v.map_or("-".into(), |v| format!("{v} us"));
        let mut rows = vec![
            row("episode", episode),
            row(
                "elapsed",
                format!("{}:{:04.1}", (elapsed / 60.0) as u64, elapsed % 60.0),
            ),
            row(
                "successes",
                format!("{} of {} finished", s.successes, s.finished),
            ),
            row("tracking", tracking),
            row(
                "safety",
                format!(
                    "{safety}   held {} steps, recovering {} steps",
                    s.hold_steps, s.recovering_steps
                ),
            ),
            row(
                "wrist",
                format!(
                    "{wrist}   calibrations {}, re-calibrations {}",
                    s.calibrations, s.recalibrations
                ),
            ),
            row(
                "loop jitter",
                format!("p99 {} (last second)", us(s.loop_jitter_p99_us)),
            ),
            row(
                "frame->command",
                format!("p99 {} (last second)", us(s.frame_to_command_p99_us)),
            ),
            row("live view", view),
        ];
        let stream = match s.stream_connected {
            None => None,
            Some(true) => Some(format!("up   reconnects {}", s.stream_reconnects)),
            Some(false) => Some(format!(
                "lost: reconnecting (the robot holds)   reconnects {}",
                s.stream_reconnects
            )),
        };
        if let Some(stream) = stream {
            rows.insert(4, row("stream", stream));
        }
        rows
    }
}

/// The frames dropped: their total and the reasons that occurred.
fn drops_text(drops: &[u64; DROP_KINDS.len()]) -> String {
    let total: u64 = drops.iter().sum();
    let reasons: Vec<String> = DROP_KINDS
        .iter()
        .zip(drops)
        .filter(|(_, &n)| n > 0)
        .map(|(k, n)| format!("{} {n}", drop_name(*k)))
        .collect();
    match reasons.is_empty() {
        true => format!("drops {total}"),
        false => format!("drops {total} ({})", reasons.join(", ")),
    }
}

/// A drop reason as the session summary words it.
fn drop_name(kind: DropKind) -> &'static str {
    match kind {
        DropKind::Malformed => "malformed",
        DropKind::JointSet => "joint set",
        DropKind::NonFinite => "non-finite",
        DropKind::NotRotation => "not a rotation",
        DropKind::AbsurdPosition => "absurd position",
        DropKind::WristJump => "wrist jump",
        DropKind::Duplicate => "duplicate",
        DropKind::OutOfOrder => "out of order",
        DropKind::Oversized => "oversized",
        DropKind::Future => "future",
        DropKind::TimeBaseReset => "time-base reset",
        DropKind::Late => "late",
    }
}

/// Leaves at once (Ctrl-C twice), as the Ctrl-C handler does without a
/// console: the terminal restored, the captured log lines printed.
fn abort() -> ! {
    // Exiting anyway: a terminal that cannot be restored is reported by the shell.
    let _ = ratatui::try_restore();
    print_captured_logs();
    std::process::exit(130);
}

/// Log lines captured while a console runs; `None` when none runs.
static CAPTURED: Mutex<Option<CapturedLogs>> = Mutex::new(None);

/// The log lines written while a console runs.
#[derive(Debug, Default)]
struct CapturedLogs {
    /// The newest [`LOG_LINES_KEPT`] lines, without terminal escapes.
    lines: VecDeque<String>,
    /// Lines dropped past that.
    dropped: u64,
}

impl CapturedLogs {
    /// Keeps the lines of `text`.
    fn push(&mut self, text: &[u8]) {
        let text = strip_escapes(&String::from_utf8_lossy(text));
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            if self.lines.len() == LOG_LINES_KEPT {
                self.lines.pop_front();
                self.dropped += 1;
            }
            self.lines.push_back(line.trim_end().to_string());
        }
    }
}

/// The captured lines' lock (a panic while it was held loses nothing worth keeping).
fn captured() -> MutexGuard<'static, Option<CapturedLogs>> {
    CAPTURED.lock().unwrap_or_else(|e| e.into_inner())
}

/// Sends log lines to the console from now on.
fn start_capturing_logs() {
    *captured() = Some(CapturedLogs::default());
}

/// The newest `n` captured lines.
fn recent_logs(n: usize) -> Vec<String> {
    captured().as_ref().map_or_else(Vec::new, |c| {
        c.lines
            .iter()
            .skip(c.lines.len().saturating_sub(n))
            .cloned()
            .collect()
    })
}

/// Sends log lines to standard error again, printing the captured ones there.
fn print_captured_logs() {
    let Some(c) = captured().take() else {
        return;
    };
    let mut err = io::stderr().lock();
    if c.dropped > 0 {
        let _ = writeln!(err, "({} earlier log lines left out)", c.dropped);
    }
    for line in &c.lines {
        let _ = writeln!(err, "{line}");
    }
}

/// `text` without terminal escape sequences (the colours of log lines).
fn strip_escapes(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(ch) = chars.next() {
        if ch != '\x1b' {
            out.push(ch);
            continue;
        }
        // CSI: ESC [ parameters, ending with a byte in @..~.
        if chars.next() == Some('[') {
            for c in chars.by_ref() {
                if ('@'..='~').contains(&c) {
                    break;
                }
            }
        }
    }
    out
}

/// Where the process's log lines go (`tracing`'s writer): standard error,
/// or the operator console while one runs.
#[derive(Debug, Clone, Copy, Default)]
pub struct LogWriter;

impl<'w> tracing_subscriber::fmt::MakeWriter<'w> for LogWriter {
    type Writer = LogWriter;

    fn make_writer(&'w self) -> Self::Writer {
        LogWriter
    }
}

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut c = captured();
        match c.as_mut() {
            Some(logs) => {
                logs.push(buf);
                Ok(buf.len())
            }
            None => {
                drop(c);
                io::stderr().write(buf)
            }
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        io::stderr().flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::TaskKind;
    use dexbridge_bridge::tracking::DropCounts;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;

    fn config(episodes: usize) -> SessionConfig {
        SessionConfig::virtual_operator("console-test", TaskKind::Lift, episodes, 0)
            .expect("the embedded retargeting map")
    }

    fn screen(console: &Console, s: &LiveSnapshot, logs: &[String]) -> String {
        let mut t = Terminal::new(TestBackend::new(90, 24)).expect("terminal");
        t.draw(|f| console.draw(f, s, logs)).expect("draw");
        let b = t.backend().buffer();
        b.content
            .chunks(b.area.width as usize)
            .map(|row| row.iter().map(|c| c.symbol()).collect::<String>())
            .collect::<Vec<_>>()
            .join("\n")
    }

    fn press(console: &mut Console, code: KeyCode) -> KeyOutcome {
        console.on_key(KeyEvent::new(code, KeyModifiers::NONE))
    }

    #[test]
    fn the_console_shows_every_field_of_the_live_status() {
        let mut cfg = config(5);
        cfg.view = Some(crate::teleop::stages::view::ViewAddr::default_local());
        let control = SessionControl::default();
        let live = &control.live;
        live.view_started(Some(8766));
        live.stream(Some(false), 2);
        live.episode_started(2);
        for _ in 0..150 {
            live.step_taken(GateState::Following, 52, 7);
        }
        live.episodes_finished(2, 1);
        let mut dropped = DropCounts::default();
        dropped.add(DropKind::WristJump);
        dropped.add(DropKind::WristJump);
        dropped.add(DropKind::Late);
        live.frames(400, &dropped);
        live.calibration(true, 3);
        let now = now_ns();
        live.loop_jitter.push(now - 66_000, now);
        live.frame_to_command.push(now - 1_500_000, now);
        let mut console = Console::new(&cfg, &control);
        let t0 = Instant::now();
        console.observe(&live.snapshot(now_ns(), WINDOW), t0);
        live.frames(445, &dropped);
        let snap = live.snapshot(now_ns(), WINDOW);
        console.observe(&snap, t0 + Duration::from_millis(500));
        let s = screen(&console, &snap, &["a warning".into()]);
        for field in [
            "lift via virtual-operator",
            "episode         3/5   step 150 (1.50 s)   restarts 0",
            "elapsed         0:0",
            "1 of 2 finished",
            "90.0 Hz   drops 3 (wrist jump 2, late 1)",
            "stream          lost: reconnecting (the robot holds)   reconnects 2",
            "following   held 52 steps, recovering 7 steps",
            "calibrated   calibrations 3, re-calibrations 0",
            "loop jitter     p99 66 us (last second)",
            "frame->command  p99 1500 us (last second)",
            "live view       ws://127.0.0.1:8766   (Foxglove: Open connection",
            "a warning",
            "q end session",
        ] {
            assert!(s.contains(field), "no {field:?} in\n{s}");
        }
    }

    #[test]
    fn keys_become_session_requests() {
        let cfg = config(1);
        let control = SessionControl::default();
        let mut console = Console::new(&cfg, &control);
        press(&mut console, KeyCode::Char('c'));
        assert!(control.recalibrate.load(Ordering::Relaxed));
        control.live.recalibrated();
        console.observe(&control.live.snapshot(0, WINDOW), Instant::now());
        let s = screen(&console, &control.live.snapshot(0, WINDOW), &[]);
        assert!(s.contains("re-calibrated: the hand maps"), "{s}");
        press(&mut console, KeyCode::Char('r'));
        assert!(control.restart_episode.load(Ordering::Relaxed));
        press(&mut console, KeyCode::Char(' '));
        assert!(control.pause.load(Ordering::Relaxed));
        control.live.episode_started(0);
        control.live.step_taken(GateState::Holding, 1, 0);
        let s = screen(&console, &control.live.snapshot(now_ns(), WINDOW), &[]);
        assert!(s.contains("held (paused)"), "{s}");
        assert!(s.contains("paused: the robot holds; space resumes"), "{s}");
        press(&mut console, KeyCode::Char(' '));
        assert!(!control.pause.load(Ordering::Relaxed));
        assert!(!control.stop.load(Ordering::Relaxed));
        assert_eq!(press(&mut console, KeyCode::Char('q')), KeyOutcome::Handled);
        assert!(control.stop.load(Ordering::Relaxed));
        let ctrl_c = KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL);
        assert_eq!(console.on_key(ctrl_c), KeyOutcome::Abort);
    }

    #[test]
    fn captured_log_lines_lose_their_colours_and_keep_the_newest() {
        let mut c = CapturedLogs::default();
        c.push(b"\x1b[33m WARN\x1b[0m dexbridge: one\ntwo\n\n");
        assert_eq!(c.lines, [" WARN dexbridge: one", "two"]);
        for i in 0..LOG_LINES_KEPT {
            c.push(format!("line {i}\n").as_bytes());
        }
        assert_eq!(c.dropped, 2);
        assert_eq!(c.lines.back().map(String::as_str), Some("line 999"));
    }
}
