//! The multi-process runtime: one plant process and one process per agent, over iceoryx2.

use crate::summary::{EventRecord, FailureRecord, StepRecord, Summary};
use crate::RunOptions;
use anyhow::{bail, Context};
use dyncoop_protocol::transport::{
    new_secret, secret_hex, Direction, Endpoint, RunNamespace, ZenohSpec, MAX_AGENTS,
};
use dyncoop_protocol::{
    now_us, AgentId, Control, DecodeError, Message, Payload, ProcessName, Scenario, TopologyCause,
    PROTOCOL_VERSION,
};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Seconds the launcher waits for remote agents to join (they are started by hand).
const REMOTE_JOIN_S: f64 = 300.0;

/// How an agent ended: its process exited (a child), or it failed elsewhere (a remote
/// agent whose session ended, or one that hung).
enum Exit {
    Process(std::process::ExitStatus),
    Failed(String),
    /// A removed remote agent whose session ended.
    Left,
}

impl Exit {
    fn success(&self) -> bool {
        matches!(self, Exit::Left) || matches!(self, Exit::Process(s) if s.success())
    }
}

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Exit::Process(s) => s.fmt(f),
            Exit::Failed(why) => f.write_str(why),
            Exit::Left => f.write_str("left"),
        }
    }
}

/// A TCP port on loopback that nothing listens on now (for the Zenoh router).
fn free_port() -> anyhow::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

/// The run id of a run folder (written into `run.json` by [`run_processes`]).
pub fn read_run_id(dir: &Path) -> anyhow::Result<u64> {
    let text = std::fs::read_to_string(dir.join("run.json"))
        .with_context(|| format!("{} is not a live run folder (no run.json)", dir.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).context("run.json is malformed")?;
    v["run"].as_u64().context("run.json has no run id")
}

fn bin_dir() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let mut dir = exe
        .parent()
        .context("executable has no folder")?
        .to_path_buf();
    // Test binaries live in target/<profile>/deps; the process binaries one level up.
    if dir.ends_with("deps") {
        dir.pop();
    }
    Ok(dir)
}

fn spawn(
    dir: &Path,
    exe: &Path,
    args: &[String],
    name: ProcessName,
    env: &[(&str, String)],
) -> anyhow::Result<Child> {
    if !exe.exists() {
        bail!("{} not found: build the workspace (cargo build --release) so the launcher finds its sibling binaries", exe.display());
    }
    let stderr = std::fs::File::create(dir.join(format!("{name}.stderr")))?;
    Command::new(exe)
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .with_context(|| format!("spawning {}", exe.display()))
}

struct Launch {
    ep: Endpoint,
    run: u64,
    epoch: u32,
    alive: BTreeSet<AgentId>,
    /// A task switch announced but not yet in force: `(from_step, phase)`.
    pending_switch: Option<(u32, u32)>,
    /// The live view (`--live`), if served.
    live: Option<crate::live::Live>,
}

impl Launch {
    fn msg(&self, step: u32, payload: Payload) -> Message {
        Message::control(self.run, 0, self.epoch, step, payload)
    }

    fn broadcast(&mut self, step: u32, c: Control, all: &[AgentId]) -> anyhow::Result<()> {
        let mut wake: Vec<ProcessName> = all.iter().map(|&a| ProcessName::Agent(a)).collect();
        wake.push(ProcessName::Plant);
        wake.push(ProcessName::Remote);
        let m = self.msg(step, Payload::Control(c));
        self.ep.send(&m, &wake)?;
        if let Some(live) = &self.live {
            live.publish(Direction::Send, ProcessName::Launcher, &wake, &m);
        }
        Ok(())
    }

    fn announce(
        &mut self,
        s: &Scenario,
        from_step: u32,
        gone: &[AgentId],
        cause: TopologyCause,
    ) -> anyhow::Result<u32> {
        for g in gone {
            self.alive.remove(g);
        }
        self.epoch += 1;
        let neighbours = s.topology(&self.alive);
        tracing::info!(
            epoch = self.epoch,
            from_step,
            ?gone,
            %cause,
            "announcing topology"
        );
        self.broadcast(
            from_step,
            Control::Topology {
                epoch: self.epoch,
                from_step,
                neighbours,
                cause,
            },
            &s.agent_ids(),
        )?;
        let epoch = self.epoch;
        // A switch announced for a later step has the lower epoch, and agents and plant
        // drop what is older than the epoch they are in: announce it again after this.
        if let Some((f, phase)) = self.pending_switch.filter(|(f, _)| from_step <= *f) {
            self.announce_switch(s, f, phase)?;
        }
        Ok(epoch)
    }

    /// Announce a task switch to `phase` from `from_step` on: a new epoch, same agents.
    fn announce_switch(&mut self, s: &Scenario, from_step: u32, phase: u32) -> anyhow::Result<u32> {
        self.epoch += 1;
        self.pending_switch = Some((from_step, phase));
        tracing::info!(
            epoch = self.epoch,
            from_step,
            phase,
            "announcing a task switch"
        );
        self.broadcast(
            from_step,
            Control::SwitchTask {
                epoch: self.epoch,
                from_step,
                phase,
            },
            &s.agent_ids(),
        )?;
        Ok(self.epoch)
    }
}

/// Run `s` as processes. Returns the summary and the run folder.
pub fn run_processes(
    s: &Scenario,
    opts: &RunOptions,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<(Summary, PathBuf)> {
    let most = MAX_AGENTS;
    if s.agents.len() > most {
        bail!(
            "{} has {} agents; a process run holds at most {most} (the plant and the launcher \
             hear every agent, and the shared memory grows with the square of the agents); \
             run it with --in-process",
            s.name,
            s.agents.len(),
        );
    }
    let net = &opts.network;
    if let Some(&a) = net
        .remote_agents
        .iter()
        .find(|a| !s.agent_ids().contains(a))
    {
        bail!(
            "--remote-agents names agent {a}, which {} does not have",
            s.name
        );
    }
    if !net.remote_agents.is_empty() && !net.zenoh {
        bail!("remote agents join over Zenoh: add --transport zenoh");
    }
    if let Some(l) = &net.listen {
        if !l.starts_with("tcp/") || l.ends_with(":0") || !l.contains(':') {
            bail!(
                "--zenoh-listen {l}: give a TCP endpoint with its port, tcp/<ip>:<port> \
                 (without --zenoh-listen a free port on 127.0.0.1 is taken)"
            );
        }
    }
    let folder = crate::prepare_run(s, opts)?;
    let (dir, steps) = (folder.dir.clone(), folder.steps);
    // Left by an earlier run into the same folder, they would send `launcher remove`
    // and remote agents to a router that is not there.
    for f in ["zenoh.json", "remote-agents.txt", "live.json"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let run = {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        std::fs::canonicalize(&dir)?.hash(&mut h);
        std::process::id().hash(&mut h);
        now_us().hash(&mut h);
        h.finish()
    };
    std::fs::write(
        dir.join("run.json"),
        serde_json::json!({ "run": run, "launcher_pid": std::process::id() }).to_string(),
    )?;
    // Only this user can read the folder (with the secret for `launcher remove`); the
    // children get the secret in their environment.
    let secret = new_secret().context("making the run's secret")?;
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700))?;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(dir.join("run.secret"))?;
        std::io::Write::write_all(&mut f, secret_hex(&secret).as_bytes())?;
    }
    let mut ns = RunNamespace::for_scenario(run, s).with_secret(secret);
    if net.zenoh {
        let listen = match &net.listen {
            Some(l) => l.clone(),
            None => format!("tcp/127.0.0.1:{}", free_port()?),
        };
        ns = ns.with_zenoh(ZenohSpec::Router {
            listen: vec![listen.clone()],
        });
        // For `launcher remove` and for agents joining from elsewhere.
        write_whole(
            &dir.join("zenoh.json"),
            &serde_json::json!({ "listen": listen, "connect": ns.zenoh.as_ref().map(|z| z.local_connect()) })
                .to_string(),
        )?;
    }
    let traffic = dir.join("traffic");
    if opts.record {
        std::fs::create_dir_all(&traffic)?;
        ns = ns.with_recording(traffic.clone());
    }
    // Before any clean-up of dead nodes, which may reach iceoryx2's global configuration.
    ns.install_global_config();
    let stale = RunNamespace::clean_stale_runs();
    if stale > 0 {
        tracing::info!(stale, "removed shared memory of dead runs");
    }
    ns.remove_all();
    let result = supervise(&Ctx {
        s,
        dir: &dir,
        steps,
        run,
        ns: &ns,
        opts,
        stop: &stop,
    });
    ns.remove_all();
    let (mut summary, outcome) = result;
    // Whatever happened, the plant's per-step records become the summary.
    summary.per_step = read_steps(&dir.join("steps.jsonl"));
    summary.steps_done = summary.per_step.len() as u32;
    summary.qp_fallbacks = summary.per_step.iter().map(|r| r.qp_fallbacks as u64).sum();
    summary.qp_backend_fallbacks = summary
        .per_step
        .iter()
        .map(|r| r.qp_backend_fallbacks as u64)
        .sum();
    for r in &summary.per_step {
        for (sender, n) in &r.dropped_messages {
            *summary.dropped_messages.entry(sender.clone()).or_default() += n;
        }
    }
    if opts.record {
        // The per-process records stay if they cannot be merged: nothing recorded is lost.
        match crate::record::merge(s, &traffic, &dir.join("traffic.mcap")) {
            Ok(n) => {
                tracing::info!(messages = n, "traffic.mcap written");
                let _ = std::fs::remove_dir_all(&traffic);
            }
            Err(e) => {
                tracing::error!(error = %e, "traffic.mcap not written; the records are in traffic/")
            }
        }
    }
    crate::finish_run(s, &dir, &mut summary, &outcome)?;
    outcome.map(|()| (summary, dir))
}

/// Follows `steps.jsonl` as the plant appends to it.
struct Tail {
    path: PathBuf,
    offset: u64,
    partial: String,
    last: Option<StepRecord>,
}

impl Tail {
    fn new(path: PathBuf) -> Self {
        Self {
            path,
            offset: 0,
            partial: String::new(),
            last: None,
        }
    }

    /// The newest complete record.
    fn latest(&mut self) -> Option<StepRecord> {
        use std::io::{Read, Seek, SeekFrom};
        if let Ok(mut f) = std::fs::File::open(&self.path) {
            let mut chunk = String::new();
            if f.seek(SeekFrom::Start(self.offset)).is_ok() && f.read_to_string(&mut chunk).is_ok()
            {
                self.offset += chunk.len() as u64;
                self.partial.push_str(&chunk);
                while let Some(i) = self.partial.find('\n') {
                    let line: String = self.partial.drain(..=i).collect();
                    if let Ok(r) = serde_json::from_str(&line) {
                        self.last = Some(r);
                    }
                }
            }
        }
        self.last.clone()
    }
}

fn read_steps(path: &Path) -> Vec<StepRecord> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    // A line cut by a crash (the last, without its newline) is skipped; a complete line
    // that does not read is reported, never dropped silently.
    let complete = if text.ends_with('\n') {
        text.as_str()
    } else {
        text.rsplit_once('\n').map_or("", |(head, _)| head)
    };
    complete
        .lines()
        .filter_map(|l| match serde_json::from_str(l) {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::warn!(file = %path.display(), error = %e, "unreadable step record");
                None
            }
        })
        .collect()
}

/// What the supervision of one run needs.
#[derive(Clone, Copy)]
struct Ctx<'a> {
    s: &'a Scenario,
    dir: &'a Path,
    steps: u32,
    run: u64,
    ns: &'a RunNamespace,
    opts: &'a RunOptions,
    stop: &'a AtomicBool,
}

fn supervise(ctx: &Ctx<'_>) -> (Summary, anyhow::Result<()>) {
    let (s, steps) = (ctx.s, ctx.steps);
    let started = Instant::now();
    let mut summary = Summary::new(&s.name, "processes", steps);
    let mut children: BTreeMap<ProcessName, Child> = BTreeMap::new();
    let r = supervise_inner(ctx, &mut summary, &mut children);
    // Stop every child that is still there.
    let deadline = Instant::now() + Duration::from_secs(5);
    for (name, c) in children.iter_mut() {
        while Instant::now() < deadline && matches!(c.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(20));
        }
        if matches!(c.try_wait(), Ok(None)) {
            tracing::warn!(child = %name, "did not exit; killing it");
            let _ = c.kill();
            let _ = c.wait();
        }
    }
    summary.wall_time_s = started.elapsed().as_secs_f64();
    (summary, r)
}

fn supervise_inner(
    ctx: &Ctx<'_>,
    summary: &mut Summary,
    children: &mut BTreeMap<ProcessName, Child>,
) -> anyhow::Result<()> {
    let s = ctx.s;
    let mut ep = Endpoint::new(ctx.ns, ProcessName::Launcher)?;
    ep.connect(ProcessName::Plant)?;
    ep.connect(ProcessName::Remote)?;
    for a in s.agent_ids() {
        ep.connect(ProcessName::Agent(a))?;
    }
    // Before the children start, so a viewer sees the run from its first message.
    let live = match ctx.opts.live {
        Some(port) => {
            let live = crate::live::Live::start(s, port)?;
            eprintln!("live view: ws://{} (Foxglove: Open connection)", live.addr);
            write_whole(
                &ctx.dir.join("live.json"),
                &serde_json::json!({ "url": format!("ws://{}", live.addr) }).to_string(),
            )?;
            Some(live)
        }
        None => None,
    };
    spawn_children(ctx, children)?;
    let mut l = Launch {
        ep,
        run: ctx.run,
        epoch: 0,
        alive: s.agent_ids().into_iter().collect(),
        pending_switch: None,
        live,
    };
    ready_barrier(ctx, &mut l, children)?;
    let all = s.agent_ids();
    l.broadcast(
        0,
        Control::Topology {
            epoch: 0,
            from_step: 0,
            neighbours: s.topology(&l.alive),
            cause: TopologyCause::Start,
        },
        &all,
    )?;
    let mut sup = Supervisor {
        ctx: *ctx,
        l,
        all: all.clone(),
        summary,
        children,
        latest: 0,
        announced: BTreeSet::new(),
        removed_by_us: BTreeMap::new(),
        last_heard: all.iter().map(|&a| (a, Instant::now())).collect(),
        hung: BTreeSet::new(),
        silence: Duration::from_secs_f64(s.runtime.deadline_s / 2.0),
        progress: crate::progress::Progress::new(ctx.steps, ctx.opts.progress),
        tail: Tail::new(ctx.dir.join("steps.jsonl")),
    };
    loop {
        if ctx.stop.load(Ordering::SeqCst) {
            sup.l.broadcast(sup.latest, Control::Shutdown, &sup.all)?;
            bail!("interrupted by the user at step {}", sup.latest);
        }
        let inbox = sup.drain();
        if let Some(error) = inbox.finished {
            return sup.finish(error);
        }
        sup.announce_scripted_events()?;
        sup.handle_remove_requests(inbox.requests)?;
        sup.kill_hung()?;
        sup.reap()?;
        sup.departures()?;
        sup.l.ep.wait(Duration::from_millis(100));
    }
}

/// Start the plant and one process per agent; their pids go to `pids.json`.
fn spawn_children(
    ctx: &Ctx<'_>,
    children: &mut BTreeMap<ProcessName, Child>,
) -> anyhow::Result<()> {
    let (dir, run) = (ctx.dir, ctx.run);
    let env = ctx.ns.child_env();
    let bins = bin_dir()?;
    let scenario_path = dir.join("scenario.toml");
    children.insert(
        ProcessName::Plant,
        spawn(
            dir,
            &bins.join("plant-sim"),
            &[
                "--run-dir".into(),
                dir.display().to_string(),
                "--run".into(),
                run.to_string(),
                "--steps".into(),
                ctx.steps.to_string(),
            ],
            ProcessName::Plant,
            &env,
        )?,
    );
    for a in ctx.s.agent_ids() {
        if ctx.opts.network.remote_agents.contains(&a) {
            continue;
        }
        let name = ProcessName::Agent(a);
        let args = vec![
            "--scenario".into(),
            scenario_path.display().to_string(),
            "--id".into(),
            a.to_string(),
            "--run".into(),
            run.to_string(),
            "--log".into(),
            dir.join(format!("{name}.log")).display().to_string(),
        ];
        children.insert(name, spawn(dir, &bins.join("agent"), &args, name, &env)?);
    }
    if !ctx.opts.network.remote_agents.is_empty() {
        let connect = match &ctx.ns.zenoh {
            Some(ZenohSpec::Router { listen }) => listen.join(","),
            _ => String::new(),
        };
        let mut text = format!(
            "# Start each remote agent (on any host that reaches {connect}; replace an \
             unspecified address by this host's) with the run's scenario and secret:\n"
        );
        for &a in &ctx.opts.network.remote_agents {
            let name = ProcessName::Agent(a);
            text += &format!(
                "agent --scenario scenario.toml --id {a} --run {run} --log {name}.log \
                 --connect {connect} --secret-file run.secret\n"
            );
        }
        std::fs::write(dir.join("remote-agents.txt"), &text)?;
        eprintln!(
            "{text}(also in {})",
            dir.join("remote-agents.txt").display()
        );
    }
    // For tools and tests that need to signal a process of the run.
    let pids: BTreeMap<&ProcessName, u32> = children.iter().map(|(n, c)| (n, c.id())).collect();
    std::fs::write(dir.join("pids.json"), serde_json::to_string_pretty(&pids)?)?;
    Ok(())
}

/// Every process connected before anyone sends.
fn ready_barrier(
    ctx: &Ctx<'_>,
    l: &mut Launch,
    children: &mut BTreeMap<ProcessName, Child>,
) -> anyhow::Result<()> {
    let mut ready: BTreeSet<ProcessName> = BTreeSet::new();
    let mut expected: BTreeSet<ProcessName> = children.keys().copied().collect();
    expected.extend(
        ctx.opts
            .network
            .remote_agents
            .iter()
            .map(|&a| ProcessName::Agent(a)),
    );
    // Remote agents are started by hand: they get longer.
    let deadline_s = if ctx.opts.network.remote_agents.is_empty() {
        ctx.s.runtime.deadline_s
    } else {
        ctx.s.runtime.deadline_s.max(REMOTE_JOIN_S)
    };
    let until = Instant::now() + Duration::from_secs_f64(deadline_s);
    while !expected.is_subset(&ready) {
        // A remote agent cannot be watched as a child: its Zenoh session tells.
        if let Some(gone) =
            l.ep.departed()
                .into_iter()
                .find(|n| expected.contains(n) && !children.contains_key(n))
        {
            bail!("{gone} (remote) left during start-up: its Zenoh session ended; see its own log");
        }
        for (peer, _, m) in l.ep.drain() {
            if expected.contains(&peer) && ready_from(peer, &m)? {
                ready.insert(peer);
            }
        }
        for (name, c) in children.iter_mut() {
            if let Ok(Some(status)) = c.try_wait() {
                bail!(
                    "{name} exited during start-up ({status}); see {}",
                    ctx.dir.join(format!("{name}.stderr")).display()
                );
            }
        }
        if Instant::now() > until {
            bail!(
                "processes not ready within {deadline_s} s: {:?} missing",
                expected
                    .difference(&ready)
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
            );
        }
        l.ep.wait(Duration::from_millis(100));
    }
    Ok(())
}

/// Whether a start-up message of process `peer` says it is ready. A process of another
/// build speaks another protocol version: every message it sends is rejected, so without
/// this it would only show as "not ready" when the deadline passes.
fn ready_from(peer: ProcessName, m: &Result<Message, DecodeError>) -> anyhow::Result<bool> {
    match m {
        Ok(Message {
            payload: Payload::Ready,
            ..
        }) => Ok(true),
        Err(DecodeError::Version { got }) => bail!(
            "{peer} speaks protocol version {got} and this launcher {PROTOCOL_VERSION}: their \
             binaries come from different builds (rebuild all of them: cargo build --release \
             --workspace)"
        ),
        _ => Ok(false),
    }
}

/// What one pass over the launcher's inbox brought.
struct Inbox {
    /// The plant finished (with an error if it ended early).
    finished: Option<Option<String>>,
    /// `launcher remove` requests.
    requests: Vec<Vec<AgentId>>,
}

/// The launcher's state while a run goes.
struct Supervisor<'a, 'c> {
    ctx: Ctx<'c>,
    l: Launch,
    all: Vec<AgentId>,
    summary: &'a mut Summary,
    children: &'a mut BTreeMap<ProcessName, Child>,
    /// The step under way (from the plant's measurements).
    latest: u32,
    /// Scripted events already announced, by step.
    announced: BTreeSet<u32>,
    /// Agents we removed, and the first step without them: until then they are still
    /// needed, and a crash of theirs is a failure like any other.
    removed_by_us: BTreeMap<AgentId, u32>,
    /// Every agent's service is heard here: an agent silent for half the deadline (agents
    /// publish a keep-alive every eighth of it while idle) is hung, and killed, so that
    /// its neighbours, whose own waits end at the full deadline, re-solve without it.
    last_heard: BTreeMap<AgentId, Instant>,
    hung: BTreeSet<AgentId>,
    silence: Duration,
    progress: crate::progress::Progress,
    tail: Tail,
}

impl Supervisor<'_, '_> {
    fn drain(&mut self) -> Inbox {
        let mut inbox = Inbox {
            finished: None,
            requests: Vec::new(),
        };
        for (peer, _, m) in self.l.ep.drain() {
            let Ok(m) = m else { continue };
            if let Some(live) = &self.l.live {
                live.publish(Direction::Recv, ProcessName::Launcher, &[peer], &m);
            }
            // A sign of life only from the agent itself: a message of this run (so with
            // its secret) naming the service's agent. A stranger's cannot keep a hung
            // agent alive.
            if let Some(id) = peer
                .agent()
                .filter(|&id| m.header.run == self.ctx.run && m.header.sender == id)
            {
                self.last_heard.insert(id, Instant::now());
            }
            match m.payload {
                Payload::Measurement(_) if peer == ProcessName::Plant => {
                    if m.header.step > self.latest {
                        self.report_progress(m.header.step);
                    }
                    self.latest = m.header.step;
                    // The plant publishes a switch's first step only once it is in force.
                    if self.l.pending_switch.is_some_and(|(f, _)| f <= self.latest) {
                        self.l.pending_switch = None;
                    }
                }
                Payload::Finished { error } if peer == ProcessName::Plant => {
                    inbox.finished = Some(error)
                }
                Payload::RemoveRequest { agents } if peer == ProcessName::Remote => {
                    inbox.requests.push(agents)
                }
                _ => {}
            }
        }
        inbox
    }

    fn report_progress(&mut self, step: u32) {
        let last = self.tail.latest();
        self.progress.step(
            step,
            last.as_ref().map_or(0.0, |r| r.wall_time_s),
            last.as_ref().map_or(f64::NAN, |r| r.cost.cooperation),
        );
    }

    /// The plant is done: stop everyone.
    fn finish(&mut self, error: Option<String>) -> anyhow::Result<()> {
        self.report_progress(self.ctx.steps);
        self.progress.finish();
        self.l
            .broadcast(self.ctx.steps, Control::Shutdown, &self.all)?;
        if let Some(e) = error {
            bail!("plant: {e}");
        }
        Ok(())
    }

    /// Scripted events: announced while the step before them runs; the plant holds the
    /// event's step until the announcement is in.
    fn announce_scripted_events(&mut self) -> anyhow::Result<()> {
        let s = self.ctx.s;
        for ev in &s.events {
            let due = ev.step <= self.latest + 1 && ev.step < self.ctx.steps;
            if !due || !self.announced.insert(ev.step) {
                continue;
            }
            if let Some(phase) = s.phase_switch_at(ev.step) {
                let epoch = self.l.announce_switch(s, ev.step, phase)?;
                self.summary.events.push(EventRecord {
                    step: ev.step,
                    kind: "switch_task".into(),
                    agents: Vec::new(),
                    epoch,
                });
                continue;
            }
            let gone: Vec<AgentId> = ev
                .remove
                .iter()
                .copied()
                .filter(|a| self.l.alive.contains(a))
                .collect();
            self.removed_by_us
                .extend(gone.iter().map(|&a| (a, ev.step)));
            let epoch = self
                .l
                .announce(s, ev.step, &gone, TopologyCause::Scripted)?;
            self.summary.events.push(EventRecord {
                step: ev.step,
                kind: "remove".into(),
                agents: gone,
                epoch,
            });
        }
        Ok(())
    }

    /// `launcher remove`: the agents leave at the next step.
    fn handle_remove_requests(&mut self, requests: Vec<Vec<AgentId>>) -> anyhow::Result<()> {
        for agents in requests {
            let gone: Vec<AgentId> = agents
                .into_iter()
                .filter(|a| self.l.alive.contains(a))
                .collect();
            if gone.is_empty() || gone.len() == self.l.alive.len() {
                tracing::warn!(
                    ?gone,
                    "ignoring a removal request that names no live agent or all of them"
                );
                continue;
            }
            let from = self.latest + 1;
            self.removed_by_us.extend(gone.iter().map(|&a| (a, from)));
            let epoch = self
                .l
                .announce(self.ctx.s, from, &gone, TopologyCause::Command)?;
            self.summary.events.push(EventRecord {
                step: from,
                kind: "remove (command)".into(),
                agents: gone,
                epoch,
            });
        }
        Ok(())
    }

    /// Kill agents silent for half the deadline; [`Self::reap`] then handles them. A
    /// remote agent cannot be killed from here: it fails at once (its neighbours then
    /// re-solve without it, and it leaves when it hears its removal).
    fn kill_hung(&mut self) -> anyhow::Result<()> {
        let silent: Vec<AgentId> = self
            .last_heard
            .iter()
            .filter(|&(id, heard)| {
                !self.hung.contains(id)
                    && self.l.alive.contains(id)
                    && !self.removed_by_us.contains_key(id)
                    && heard.elapsed() >= self.silence
            })
            .map(|(&id, _)| id)
            .collect();
        for id in silent {
            let name = ProcessName::Agent(id);
            let remote = self.ctx.opts.network.remote_agents.contains(&id);
            if !remote && !self.children.contains_key(&name) {
                continue;
            }
            tracing::warn!(
                agent = id,
                silent_s = self.last_heard[&id].elapsed().as_secs_f64(),
                step = self.latest,
                remote,
                "agent hung; killing it"
            );
            self.hung.insert(id);
            match self.children.get_mut(&name) {
                Some(c) => {
                    let _ = c.kill();
                }
                None => {
                    let why = format!("no message within {} s", self.silence.as_secs_f64());
                    self.agent_exited(id, name, Exit::Failed(why))?
                }
            }
        }
        Ok(())
    }

    /// Remote agents whose Zenoh session ended (killed, crashed, cut off): failures like a
    /// child's exit. The launcher's own children are reaped instead.
    fn departures(&mut self) -> anyhow::Result<()> {
        for name in self.l.ep.departed() {
            let Some(id) = name.agent() else {
                continue;
            };
            if self.ctx.opts.network.remote_agents.contains(&id) {
                // A removed agent leaves cleanly; its departure cannot tell a clean exit
                // from a kill, so within its pending removal it counts as leaving.
                let exit = if self.removed_by_us.contains_key(&id) {
                    Exit::Left
                } else {
                    Exit::Failed("its Zenoh session ended (liveliness token gone)".into())
                };
                self.agent_exited(id, name, exit)?;
            }
        }
        Ok(())
    }

    /// Failures: processes that exited without being told to.
    fn reap(&mut self) -> anyhow::Result<()> {
        let mut dead = Vec::new();
        for (name, c) in self.children.iter_mut() {
            if let Ok(Some(status)) = c.try_wait() {
                dead.push((*name, status));
            }
        }
        // Ctrl-C reaches the whole process group: children dying of SIGINT are the user's
        // interruption, not failures, once the launcher's own signal has arrived too. The
        // interruption is handled at the top of the loop (a reaped child keeps its status).
        if dead.iter().any(|(_, st)| {
            use std::os::unix::process::ExitStatusExt;
            st.signal() == Some(SIGINT)
        }) {
            let stop = self.ctx.stop;
            let until = Instant::now() + Duration::from_millis(500);
            while !stop.load(Ordering::SeqCst) && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(10));
            }
            if stop.load(Ordering::SeqCst) {
                return Ok(());
            }
        }
        for (name, status) in dead {
            self.children.remove(&name);
            if name == ProcessName::Plant {
                return Err(self.plant_exited(status));
            }
            let id: AgentId = name.agent().unwrap_or(0);
            self.agent_exited(id, name, Exit::Process(status))?;
        }
        Ok(())
    }

    fn plant_exited(&self, status: std::process::ExitStatus) -> anyhow::Error {
        // A panic goes to stderr, not to the log: show its end here.
        let dir = self.ctx.dir;
        let stderr = dir.join("plant.stderr");
        let text = std::fs::read_to_string(&stderr).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let tail = lines[lines.len().saturating_sub(5)..].join("\n");
        anyhow::anyhow!(
            "the plant exited ({status}) at step {}; see {} and {}{}",
            self.latest,
            dir.join("plant.log").display(),
            stderr.display(),
            if tail.is_empty() {
                String::new()
            } else {
                format!(", which ends:\n{tail}")
            }
        )
    }

    fn agent_exited(&mut self, id: AgentId, name: ProcessName, status: Exit) -> anyhow::Result<()> {
        let latest = self.latest;
        // A removed agent exits cleanly once its removal is in effect. One that dies
        // before (its removal pending, the step under way still waiting for it) is a
        // failure: the step is solved again without it, and so without the others of
        // its pending removal, which leave one step early.
        let pending = match self.removed_by_us.get(&id) {
            Some(&from) => !status.success() && latest < from,
            None => false,
        };
        if !pending && (self.removed_by_us.contains_key(&id) || !self.l.alive.contains(&id)) {
            return Ok(());
        }
        if self.l.alive.iter().all(|&a| a == id) {
            bail!("the last agent ({name}) failed ({status})");
        }
        tracing::warn!(agent = id, status = %status, step = latest, pending, "agent failed; re-forming the topology");
        let epoch = self
            .l
            .announce(self.ctx.s, latest, &[id], TopologyCause::Failure)?;
        if pending {
            for from in self.removed_by_us.values_mut() {
                if *from > latest {
                    *from = latest;
                }
            }
        }
        let status =
            if self.hung.contains(&id) && !self.ctx.opts.network.remote_agents.contains(&id) {
                format!(
                    "no message within {} s (killed)",
                    self.silence.as_secs_f64()
                )
            } else {
                status.to_string()
            };
        self.summary.failures.push(FailureRecord {
            agent: id,
            step: latest,
            status,
            epoch,
        });
        self.summary.events.push(EventRecord {
            step: latest,
            kind: "failure".into(),
            agents: vec![id],
            epoch,
        });
        Ok(())
    }
}

/// SIGINT's number (2 on every Unix this runs on; no libc dependency for one constant).
const SIGINT: i32 = 2;

/// Write `text` to `path` so that a reader polling for the file (a viewer, `launcher
/// remove`, a test) sees it whole or not at all: into a sibling, then renamed.
fn write_whole(path: &Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("json.part");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_process_of_another_build_is_named_at_start_up_works() {
        let other = Err(DecodeError::Version {
            got: PROTOCOL_VERSION - 1,
        });
        let agent = ProcessName::Agent(3);
        let e = ready_from(agent, &other).unwrap_err().to_string();
        assert!(
            e.contains("agent-3")
                && e.contains(&format!("version {}", PROTOCOL_VERSION - 1))
                && e.contains("different builds"),
            "{e}"
        );
        // Anything else that is not a Ready message only leaves the process not ready yet.
        assert!(!ready_from(agent, &Err(DecodeError::BadMagic)).unwrap());
        assert!(!ready_from(agent, &Err(DecodeError::Unauthenticated)).unwrap());
    }
}
