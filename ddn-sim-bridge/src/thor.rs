//! The AI2-THOR bridge: [`ThorSim`] implements [`Simulator`] by driving `ai2thor`'s
//! `Controller` in a Python sidecar ([`SIDECAR`], `python/ddn_thor.py` in the repository),
//! so `ddn eval --sim thor` runs any agent in the paper's own simulator.
//!
//! The sidecar speaks protocol `ddn-thor` version [`PROTOCOL_VERSION`] over its stdin and
//! stdout (a handshake, then one request and one response per call: a JSON header line, then
//! the raw frame bytes it announces; the script's docstring is the specification). Nothing
//! listens on a port. The sidecar sets DDN's AI2-THOR settings: gridSize 0.05 with
//! snapToGrid, MoveAhead 0.25 m, rotations and looks of 30°, visibilityDistance 1.5, a 90°
//! field of view, 300×300, depth and instance segmentation rendered.
//!
//! The house is ddn's own load of the same ProcTHOR JSON the sidecar gives AI2-THOR
//! ([`crate::procthor`]), so object ids are the file's ids on both sides: AI2-THOR's
//! `objectId` of a ProcTHOR house is the id in its JSON. [`Simulator::object_views`] asks
//! AI2-THOR for the objects' centres, pixel counts (instance masks) and boxes
//! (`instance_detections2D`, inclusive pixel ends) and computes DDN's distances from them as
//! the embedded simulator does; objects AI2-THOR adds that are not among DDN's 109 types are
//! left out, and house objects AI2-THOR does not report count as unseen.
//!
//! Frames carry RGB, depth and instance ids (AI2-THOR's instance segmentation frame, its
//! colours mapped to house objects through `color_to_object_id`: id `i + 1` is
//! `house.objects[i]`, as in the embedded simulator; other objects are 0), so the starred
//! agents name their boxes in AI2-THOR as they do here. The official environment asks for
//! the segmentation at Done only; the sidecar renders it every step (the same masks, more
//! render time in Unity).
//!
//! A [`ThorPool`] keeps idle sidecars: the next house opens in the same Unity process
//! (`Controller.reset(scene=house)`), which `ddn eval --sim thor` uses so that each worker
//! thread starts AI2-THOR once, not once per episode.
//!
//! Every way the sidecar can fail is a [`ThorError`] that says what happened and what to do:
//! Python or the script missing, ai2thor not installed, another protocol version, a sidecar
//! that dies (its exit status and the end of its stderr), hangs (the timeout), or answers
//! something that is not the protocol. After a failure every call fails with the same error;
//! a new `ThorSim` starts a new sidecar.

use std::collections::{HashMap, VecDeque};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ddn_metrics::BBox;
use serde_json::{Value, json};

use crate::action::{Action, Pose};
use crate::frame::Frame;
use crate::house::House;
use crate::sim::{EpisodeStart, ObjectView, Observation, Simulator, StepOutcome};

/// The protocol's name, in the handshake.
pub const PROTOCOL: &str = "ddn-thor";
/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u64 = 1;
/// The sidecar script, compiled in: [`ThorConfig::script`] `None` runs it with `python -c`,
/// so an installed crate needs no repository files.
pub const SIDECAR: &str = include_str!("../python/ddn_thor.py");

/// Longest header line the bridge reads (a house's object list is well under this).
const MAX_HEADER_BYTES: u64 = 16 << 20;
/// AI2-THOR's camera height above the floor, when an answer does not say.
const CAMERA_HEIGHT_M: f32 = 1.576;
/// Bytes of the sidecar's stderr kept for error messages.
const STDERR_TAIL: usize = 4096;

/// How to start the sidecar.
#[derive(Clone, Debug, PartialEq)]
pub struct ThorConfig {
    /// The Python interpreter that has `ai2thor==5.0.0` (default `python3`).
    pub python: PathBuf,
    /// The sidecar script; `None` runs the compiled-in [`SIDECAR`].
    pub script: Option<PathBuf>,
    /// Extra environment for the sidecar (`DISPLAY`, `PYTHONPATH`, ...).
    pub env: Vec<(String, String)>,
    /// Frame width and height in pixels (DDN: 300).
    pub width: u32,
    /// Frame height.
    pub height: u32,
    /// AI2-THOR's `platform` (`CloudRendering` for a headless machine), or its default.
    pub platform: Option<String>,
    /// Longest wait for the handshake and for starting the house (Unity's start-up).
    pub start_timeout: Duration,
    /// Longest wait for any other answer.
    pub step_timeout: Duration,
}

impl Default for ThorConfig {
    fn default() -> Self {
        ThorConfig {
            python: "python3".into(),
            script: None,
            env: Vec::new(),
            width: 300,
            height: 300,
            platform: None,
            start_timeout: Duration::from_secs(300),
            step_timeout: Duration::from_secs(60),
        }
    }
}

/// What went wrong with AI2-THOR or its sidecar.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ThorError {
    /// The interpreter could not be started.
    #[error(
        "cannot start the AI2-THOR sidecar with {}: {source} (is Python 3 installed? name the interpreter that has ai2thor==5.0.0 with --thor-python)",
        python.display()
    )]
    Spawn {
        /// The interpreter.
        python: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// ai2thor is not importable in the sidecar's Python.
    #[error("AI2-THOR sidecar: {0}")]
    NotInstalled(String),
    /// The sidecar speaks another protocol or version.
    #[error(
        "the AI2-THOR sidecar speaks {got}, this ddn speaks {PROTOCOL} version {PROTOCOL_VERSION}: use the sidecar of this ddn version (the compiled-in one, without --thor-script)"
    )]
    Protocol {
        /// What the handshake said.
        got: String,
    },
    /// The sidecar exited.
    #[error("the AI2-THOR sidecar exited ({status}) during {during}; its last stderr:\n{stderr}")]
    Died {
        /// The request it was answering.
        during: String,
        /// Its exit status.
        status: String,
        /// The end of its stderr.
        stderr: String,
    },
    /// The sidecar did not answer in time.
    #[error(
        "the AI2-THOR sidecar did not answer {during} within {seconds:.0} s and was stopped; its last stderr:\n{stderr}"
    )]
    Timeout {
        /// The request.
        during: String,
        /// The timeout.
        seconds: f64,
        /// The end of its stderr.
        stderr: String,
    },
    /// The sidecar answered something that is not the protocol.
    #[error("the AI2-THOR sidecar answered {during} with something that is not {PROTOCOL}: {what}")]
    Garbage {
        /// The request.
        during: String,
        /// What was wrong, with the start of the answer.
        what: String,
    },
    /// AI2-THOR refused a request.
    #[error("AI2-THOR refused {during}: {message}")]
    Refused {
        /// The request.
        during: String,
        /// AI2-THOR's message.
        message: String,
    },
    /// A step before a reset or after the episode ended.
    #[error("{0}")]
    Lifecycle(&'static str),
    /// An earlier failure: the sidecar is gone.
    #[error("the AI2-THOR sidecar failed earlier: {0}")]
    Failed(String),
}

/// A message from the sidecar: its header and the frame bytes it announced.
struct Message {
    header: Value,
    rgb: Vec<u8>,
    depth: Vec<u8>,
    seg: Vec<u8>,
}

/// Why the reader stopped.
enum ReadFault {
    Eof,
    Io(std::io::Error),
    Garbage(String),
}

/// Reads messages from the sidecar's stdout until it ends or answers garbage.
fn read_messages(stdout: impl Read, tx: std::sync::mpsc::Sender<Result<Message, ReadFault>>) {
    let mut r = BufReader::new(stdout);
    loop {
        let mut line = Vec::new();
        match (&mut r).take(MAX_HEADER_BYTES).read_until(b'\n', &mut line) {
            Ok(0) => {
                let _ = tx.send(Err(ReadFault::Eof));
                return;
            }
            Err(e) => {
                let _ = tx.send(Err(ReadFault::Io(e)));
                return;
            }
            Ok(_) => {}
        }
        let start = String::from_utf8_lossy(&line[..line.len().min(200)]).into_owned();
        let header: Value = match serde_json::from_slice(&line) {
            Ok(v @ Value::Object(_)) => v,
            _ => {
                let _ = tx.send(Err(ReadFault::Garbage(format!(
                    "a header line must be a JSON object, got {start:?}"
                ))));
                return;
            }
        };
        let mut payload = |key: &str| -> Result<Vec<u8>, ReadFault> {
            let n = header.get(key).and_then(Value::as_u64).unwrap_or(0);
            if n > 256 << 20 {
                return Err(ReadFault::Garbage(format!("{key} announces {n} bytes")));
            }
            let mut b = vec![0; n as usize];
            r.read_exact(&mut b).map_err(ReadFault::Io)?;
            Ok(b)
        };
        let msg = payload("rgb").and_then(|rgb| {
            Ok(Message {
                depth: payload("depth")?,
                seg: payload("seg")?,
                rgb,
                header: header.clone(),
            })
        });
        let stop = msg.is_err();
        if tx.send(msg).is_err() || stop {
            return;
        }
    }
}

/// An episode in progress.
#[derive(Clone, Copy, Debug)]
struct Running {
    steps: u32,
    max_steps: u32,
    ended: bool,
}

/// The agent as AI2-THOR reports it.
#[derive(Clone, Copy, Debug)]
struct AgentState {
    pose: Pose,
    x: f32,
    z: f32,
    camera_y: f32,
}

/// A running sidecar: the process, its pipes and what it said.
struct Sidecar {
    cfg: ThorConfig,
    child: Child,
    stdin: Option<ChildStdin>,
    rx: Receiver<Result<Message, ReadFault>>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    failed: Option<String>,
    ai2thor_version: String,
}

impl Drop for Sidecar {
    fn drop(&mut self) {
        if self.failed.is_none() {
            if let Some(s) = self.stdin.as_mut() {
                let _ = s
                    .write_all(b"{\"op\":\"close\"}\n")
                    .and_then(|()| s.flush());
            }
            self.stdin = None;
            let _ = self.rx.recv_timeout(Duration::from_secs(2));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Sidecar {
    /// Starts the sidecar and checks its handshake.
    fn spawn(cfg: ThorConfig) -> Result<Sidecar, ThorError> {
        let mut cmd = Command::new(&cfg.python);
        cmd.arg("-u");
        match &cfg.script {
            Some(s) => cmd.arg(s),
            None => cmd.arg("-c").arg(SIDECAR),
        };
        cmd.envs(cfg.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().map_err(|source| ThorError::Spawn {
            python: cfg.python.clone(),
            source,
        })?;
        let (Some(stdin), Some(stdout), Some(mut err)) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take())
        else {
            let _ = child.kill();
            return Err(ThorError::Failed(
                "the sidecar's pipes were not opened".into(),
            ));
        };
        let (tx, rx) = channel();
        std::thread::spawn(move || read_messages(stdout, tx));
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let tail = stderr.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 1024];
            while let Ok(n @ 1..) = err.read(&mut buf) {
                if let Ok(mut t) = tail.lock() {
                    t.extend(&buf[..n]);
                    let extra = t.len().saturating_sub(STDERR_TAIL);
                    t.drain(..extra);
                }
            }
        });
        let mut sc = Sidecar {
            cfg,
            child,
            stdin: Some(stdin),
            rx,
            stderr,
            failed: None,
            ai2thor_version: String::new(),
        };
        let timeout = sc.cfg.start_timeout;
        let hello = sc.receive("the handshake", timeout)?;
        let h = &hello.header;
        let protocol = h.get("protocol").and_then(Value::as_str);
        let version = h.get("version").and_then(Value::as_u64);
        if protocol != Some(PROTOCOL) || version != Some(PROTOCOL_VERSION) {
            let got = format!(
                "{} version {}",
                protocol.unwrap_or("an unnamed protocol"),
                version.map_or("?".into(), |v| v.to_string())
            );
            return Err(sc.fail(ThorError::Protocol { got }));
        }
        if let Some(e) = h.get("error").and_then(Value::as_str) {
            return Err(sc.fail(ThorError::NotInstalled(e.to_owned())));
        }
        sc.ai2thor_version = h
            .get("ai2thor")
            .and_then(Value::as_str)
            .unwrap_or("unknown")
            .to_owned();
        Ok(sc)
    }

    /// Opens `scene` (house JSON) in AI2-THOR: a new Controller the first time, a reset of
    /// the same one (no Unity restart) after.
    fn open(&mut self, scene: Value) -> Result<(), ThorError> {
        let (w, h) = (self.cfg.width, self.cfg.height);
        let platform = self.cfg.platform.clone();
        let req =
            json!({"op": "start", "house": scene, "width": w, "height": h, "platform": platform});
        let timeout = self.cfg.start_timeout;
        self.call("start", &req, timeout).map(|_| ())
    }

    /// The end of the sidecar's stderr.
    fn stderr_tail(&self) -> String {
        self.stderr
            .lock()
            .map(|t| {
                let (a, b) = t.as_slices();
                String::from_utf8_lossy(&[a, b].concat())
                    .trim_end()
                    .to_owned()
            })
            .unwrap_or_default()
    }

    /// Records a failure (the sidecar is stopped) and returns it.
    fn fail(&mut self, e: ThorError) -> ThorError {
        if self.failed.is_none() {
            self.failed = Some(e.to_string());
        }
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
        e
    }

    /// Waits for the next message.
    fn receive(&mut self, during: &str, timeout: Duration) -> Result<Message, ThorError> {
        if let Some(f) = &self.failed {
            return Err(ThorError::Failed(f.clone()));
        }
        match self.rx.recv_timeout(timeout) {
            Ok(Ok(m)) => Ok(m),
            Ok(Err(ReadFault::Garbage(what))) => {
                let e = ThorError::Garbage {
                    during: during.to_owned(),
                    what,
                };
                Err(self.fail(e))
            }
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                let e = ThorError::Timeout {
                    during: during.to_owned(),
                    seconds: timeout.as_secs_f64(),
                    stderr: self.stderr_tail(),
                };
                Err(self.fail(e))
            }
            Ok(Err(ReadFault::Io(e))) => Err(self.died(&format!("{during} (reading: {e})"))),
            Ok(Err(ReadFault::Eof)) | Err(RecvTimeoutError::Disconnected) => Err(self.died(during)),
        }
    }

    /// The sidecar exited: its status and stderr.
    fn died(&mut self, during: &str) -> ThorError {
        let status = self
            .child
            .wait()
            .map_or_else(|e| format!("status unknown: {e}"), |s| s.to_string());
        // The stderr reader may still be draining the pipe.
        std::thread::sleep(Duration::from_millis(50));
        let e = ThorError::Died {
            during: during.to_owned(),
            status,
            stderr: self.stderr_tail(),
        };
        self.fail(e)
    }

    /// Sends a request and waits for its answer, which must be `ok`.
    fn call(&mut self, during: &str, req: &Value, timeout: Duration) -> Result<Message, ThorError> {
        if let Some(f) = &self.failed {
            return Err(ThorError::Failed(f.clone()));
        }
        let mut line = serde_json::to_vec(req).unwrap_or_default();
        line.push(b'\n');
        let sent = match self.stdin.as_mut() {
            Some(s) => s.write_all(&line).and_then(|()| s.flush()),
            None => Err(std::io::ErrorKind::BrokenPipe.into()),
        };
        if sent.is_err() {
            // The sidecar is gone: its exit is what to report.
            return self.receive(during, Duration::from_secs(5)).and_then(|_| {
                Err(ThorError::Failed(format!(
                    "cannot write {during} to the sidecar"
                )))
            });
        }
        let m = self.receive(during, timeout)?;
        match m.header.get("ok").and_then(Value::as_bool) {
            Some(true) => Ok(m),
            Some(false) => Err(ThorError::Refused {
                during: during.to_owned(),
                message: m
                    .header
                    .get("error")
                    .and_then(Value::as_str)
                    .unwrap_or("no reason given")
                    .to_owned(),
            }),
            None => {
                let e = ThorError::Garbage {
                    during: during.to_owned(),
                    what: format!("the answer has no \"ok\": {}", shorten(&m.header)),
                };
                Err(self.fail(e))
            }
        }
    }
}

/// Idle sidecars to reuse: a [`ThorSim`] started from a pool takes an idle sidecar of the
/// same [`ThorConfig`] (AI2-THOR resets its Controller to the new house instead of starting
/// Unity again) and gives it back when it is dropped, unless it failed. Clones share the
/// pool; `ddn eval --sim thor` keeps one per run, so each worker thread starts Unity once.
#[derive(Clone, Default)]
pub struct ThorPool {
    idle: Arc<Mutex<Vec<Sidecar>>>,
}

impl std::fmt::Debug for ThorPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ThorPool")
            .field("idle", &self.idle())
            .finish()
    }
}

impl ThorPool {
    /// An empty pool.
    pub fn new() -> ThorPool {
        ThorPool::default()
    }

    /// Sidecars waiting for a house.
    pub fn idle(&self) -> usize {
        self.idle.lock().map_or(0, |v| v.len())
    }

    /// A simulator in `house` on an idle sidecar of `cfg` when there is one, else on a new
    /// one; it returns to this pool when dropped.
    pub fn start(
        &self,
        cfg: ThorConfig,
        house: Arc<House>,
        house_json: &str,
    ) -> Result<ThorSim, ThorError> {
        let reused = self.idle.lock().ok().and_then(|mut v| {
            let k = v.iter().position(|s| s.cfg == cfg)?;
            Some(v.swap_remove(k))
        });
        ThorSim::open_in(reused, Some(self.clone()), cfg, house, house_json)
    }
}

/// AI2-THOR behind the [`Simulator`] trait, through the Python sidecar (see the module docs).
pub struct ThorSim {
    sc: Option<Sidecar>,
    pool: Option<ThorPool>,
    house: Arc<House>,
    ids: HashMap<String, usize>,
    run: Option<Running>,
    agent: Option<AgentState>,
    frame: Option<Arc<Frame>>,
}

impl std::fmt::Debug for ThorSim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ThorSim")
            .field("house", &self.house.name)
            .field("ai2thor", &self.ai2thor_version())
            .finish_non_exhaustive()
    }
}

impl ThorSim {
    /// Starts a sidecar and opens `house_json` (ProcTHOR house JSON, the text `house` was
    /// loaded from) in AI2-THOR; the sidecar stops when the simulator is dropped (see
    /// [`ThorPool`] to reuse it).
    pub fn start(
        cfg: ThorConfig,
        house: Arc<House>,
        house_json: &str,
    ) -> Result<ThorSim, ThorError> {
        ThorSim::open_in(None, None, cfg, house, house_json)
    }

    fn open_in(
        reused: Option<Sidecar>,
        pool: Option<ThorPool>,
        cfg: ThorConfig,
        house: Arc<House>,
        house_json: &str,
    ) -> Result<ThorSim, ThorError> {
        let scene: Value = serde_json::from_str(house_json).map_err(|e| ThorError::Refused {
            during: "start".into(),
            message: format!("the house JSON of {} does not parse: {e}", house.name),
        })?;
        let mut sc = match reused {
            Some(sc) => sc,
            None => Sidecar::spawn(cfg)?,
        };
        sc.open(scene)?;
        let ids = house
            .objects
            .iter()
            .enumerate()
            .map(|(i, o)| (o.id.clone(), i))
            .collect();
        Ok(ThorSim {
            sc: Some(sc),
            pool,
            house,
            ids,
            run: None,
            agent: None,
            frame: None,
        })
    }

    /// AI2-THOR's version, from the sidecar's handshake.
    pub fn ai2thor_version(&self) -> &str {
        self.sc.as_ref().map_or("", |s| s.ai2thor_version.as_str())
    }

    /// The sidecar's process id (the same for simulators that reused one from a pool).
    pub fn sidecar_pid(&self) -> Option<u32> {
        self.sc.as_ref().map(|s| s.child.id())
    }

    fn sc(&mut self) -> Result<&mut Sidecar, ThorError> {
        self.sc
            .as_mut()
            .ok_or_else(|| ThorError::Failed("the sidecar is gone".into()))
    }

    fn fail(&mut self, e: ThorError) -> ThorError {
        match self.sc.as_mut() {
            Some(sc) => sc.fail(e),
            None => e,
        }
    }

    fn call(&mut self, during: &str, req: &Value) -> Result<Message, ThorError> {
        let sc = self.sc()?;
        let timeout = sc.cfg.step_timeout;
        sc.call(during, req, timeout)
    }

    /// The agent and frame of a reset or step answer.
    fn read_event(
        &mut self,
        during: &str,
        m: Message,
    ) -> Result<(bool, AgentState, Frame), ThorError> {
        let garbage = |what: String| ThorError::Garbage {
            during: during.to_owned(),
            what,
        };
        let h = &m.header;
        let num = |v: &Value, k: &str| v.get(k).and_then(Value::as_f64).map(|x| x as f32);
        let agent = h.get("agent").cloned().unwrap_or(Value::Null);
        let (Some(x), Some(z), Some(yaw), Some(horizon)) = (
            num(&agent, "x"),
            num(&agent, "z"),
            num(&agent, "yaw"),
            num(&agent, "horizon"),
        ) else {
            let e = garbage(format!("no agent x, z, yaw, horizon in {}", shorten(h)));
            return Err(self.fail(e));
        };
        let camera_y = num(&agent, "camera_y").unwrap_or(CAMERA_HEIGHT_M);
        let width = h.get("width").and_then(Value::as_u64).unwrap_or(0) as u32;
        let height = h.get("height").and_then(Value::as_u64).unwrap_or(0) as u32;
        let n = width as usize * height as usize;
        if n == 0
            || m.rgb.len() != 3 * n
            || !(m.depth.is_empty() || m.depth.len() == 4 * n)
            || !(m.seg.is_empty() || m.seg.len() == 3 * n)
        {
            let e = garbage(format!(
                "a {width}×{height} frame with {} RGB, {} depth and {} segmentation bytes",
                m.rgb.len(),
                m.depth.len(),
                m.seg.len()
            ));
            return Err(self.fail(e));
        }
        // The segmentation's colours as instance ids: house object i is id i + 1.
        let mut ids = vec![0u16; n];
        if !m.seg.is_empty() {
            let mut by_colour: HashMap<[u8; 3], u16> = HashMap::new();
            for c in h
                .get("colors")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                let entry = c.as_array().map(Vec::as_slice).unwrap_or_default();
                let (Some(r), Some(g), Some(b), Some(id)) = (
                    entry.first().and_then(Value::as_u64),
                    entry.get(1).and_then(Value::as_u64),
                    entry.get(2).and_then(Value::as_u64),
                    entry.get(3).and_then(Value::as_str),
                ) else {
                    continue;
                };
                if let Some(&i) = self.ids.get(id) {
                    by_colour.insert([r as u8, g as u8, b as u8], (i + 1) as u16);
                }
            }
            for (id, px) in ids.iter_mut().zip(m.seg.chunks_exact(3)) {
                *id = by_colour.get(&[px[0], px[1], px[2]]).copied().unwrap_or(0);
            }
        }
        let depth = if m.depth.is_empty() {
            vec![f32::INFINITY; n]
        } else {
            m.depth
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        };
        let frame = Frame {
            width,
            height,
            rgb: m.rgb,
            depth,
            ids,
            objects: if m.seg.is_empty() {
                0
            } else {
                self.house.objects.len() as u16
            },
        };
        let success = h.get("success").and_then(Value::as_bool).unwrap_or(false);
        let state = AgentState {
            pose: Pose::from_metres(x, z, yaw, horizon),
            x,
            z,
            camera_y,
        };
        Ok((success, state, frame))
    }
}

fn shorten(v: &Value) -> String {
    let s = v.to_string();
    match s.char_indices().nth(200) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s,
    }
}

impl Drop for ThorSim {
    fn drop(&mut self) {
        if let (Some(sc), Some(pool)) = (self.sc.take(), &self.pool)
            && sc.failed.is_none()
            && let Ok(mut idle) = pool.idle.lock()
        {
            idle.push(sc);
        }
    }
}

impl Simulator for ThorSim {
    type Error = ThorError;

    fn reset(&mut self, start: &EpisodeStart) -> Result<Observation, ThorError> {
        let p = start.pose;
        let req = json!({"op": "reset", "x": p.x(), "z": p.z(), "yaw": p.yaw_deg(), "horizon": p.horizon_deg()});
        let m = self.call("reset", &req)?;
        let (success, agent, frame) = self.read_event("reset", m)?;
        if !success {
            return Err(ThorError::Refused {
                during: format!("reset to {p}"),
                message: "TeleportFull failed (the pose is not reachable in AI2-THOR)".into(),
            });
        }
        self.run = Some(Running {
            steps: 0,
            max_steps: start.max_steps,
            ended: false,
        });
        self.agent = Some(agent);
        let frame = Arc::new(frame);
        self.frame = Some(frame.clone());
        Ok(Observation {
            pose: agent.pose,
            steps: 0,
            frame: Some(frame),
            last_action_success: true,
        })
    }

    fn step(&mut self, action: Action) -> Result<StepOutcome, ThorError> {
        let mut run = match self.run {
            None => return Err(ThorError::Lifecycle("step before reset")),
            Some(r) if r.ended => return Err(ThorError::Lifecycle("step after the episode ended")),
            Some(r) => r,
        };
        let during = format!("step {} (step {})", action.name(), run.steps + 1);
        let req = json!({"op": "step", "action": action.name()});
        let m = self.call(&during, &req)?;
        let (success, agent, frame) = self.read_event(&during, m)?;
        run.steps += 1;
        let done = action == Action::Done;
        let truncated = !done && run.steps >= run.max_steps;
        run.ended = done || truncated;
        self.run = Some(run);
        self.agent = Some(agent);
        let frame = Arc::new(frame);
        self.frame = Some(frame.clone());
        Ok(StepOutcome {
            observation: Observation {
                pose: agent.pose,
                steps: run.steps,
                frame: Some(frame),
                last_action_success: success,
            },
            action,
            done,
            truncated,
        })
    }

    fn pose(&self) -> Option<Pose> {
        self.agent.map(|a| a.pose)
    }

    fn object_views(&mut self) -> Result<Vec<ObjectView>, ThorError> {
        let Some(agent) = self.agent else {
            return Err(ThorError::Lifecycle("object views before reset"));
        };
        let m = self.call("objects", &json!({"op": "objects"}))?;
        let Some(list) = m.header.get("objects").and_then(Value::as_array) else {
            let e = ThorError::Garbage {
                during: "objects".into(),
                what: format!("no object list in {}", shorten(&m.header)),
            };
            return Err(self.fail(e));
        };
        // (centre, pixels, box) by house index.
        let mut seen: HashMap<usize, ([f32; 3], u32, Option<BBox>)> = HashMap::new();
        for o in list {
            let Some(&i) = o
                .get("id")
                .and_then(Value::as_str)
                .and_then(|id| self.ids.get(id))
            else {
                continue;
            };
            let c = o.get("center").and_then(Value::as_array);
            let centre = match c.map(|c| c.iter().filter_map(Value::as_f64).collect::<Vec<_>>()) {
                Some(c) if c.len() == 3 => [c[0] as f32, c[1] as f32, c[2] as f32],
                _ => self.house.objects[i].center,
            };
            let pixels = o.get("pixels").and_then(Value::as_u64).unwrap_or(0) as u32;
            let bbox = o.get("bbox").and_then(Value::as_array).and_then(|b| {
                let v: Vec<u32> = b
                    .iter()
                    .filter_map(Value::as_u64)
                    .map(|x| x as u32)
                    .collect();
                (v.len() == 4 && v[2] >= v[0] && v[3] >= v[1])
                    .then(|| BBox::from_inclusive(v[0], v[1], v[2], v[3]))
            });
            seen.insert(i, (centre, pixels, bbox));
        }
        Ok(self
            .house
            .objects
            .iter()
            .enumerate()
            .map(|(i, o)| {
                let (c, pixels, bbox) = seen.get(&i).copied().unwrap_or((o.center, 0, None));
                let eye = [agent.x, agent.camera_y, agent.z];
                let bbox = if pixels > 0 { bbox } else { None };
                ObjectView::seen_from(i, o, c, eye, pixels, bbox)
            })
            .collect())
    }

    fn house(&self) -> &Arc<House> {
        &self.house
    }

    fn current_frame(&mut self) -> Result<Arc<Frame>, ThorError> {
        self.frame
            .clone()
            .ok_or(ThorError::Lifecycle("no frame before reset"))
    }
}
