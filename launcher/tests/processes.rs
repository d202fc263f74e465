//! The multi-process runtime, driven through the real `launcher` binary: determinism
//! against the in-process mode, scripted removal, removal on command, SIGKILL of an agent,
//! and concurrent runs. Each run gets its own folder and iceoryx2 namespace; every wait
//! has a watchdog so a hang fails the test instead of blocking the suite.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

mod common;
use common::RunDir;

const WATCHDOG: Duration = Duration::from_secs(300);

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `satellites_short.toml` made light for tests: the same constellation, problem and
/// removal at step 15, with L = 2, K = 10 and a 10 s deadline.
/// Without `keep_event` the removal is dropped (for runs shorter than 16 steps).
fn light_scenario(tag: &str, steps: u32, keep_event: bool) -> (PathBuf, RunDir) {
    let dir = RunDir::new(&format!("proc-{tag}"));
    let mut text = std::fs::read_to_string(root().join("scenarios/satellites_short.toml")).unwrap();
    if !keep_event {
        text.truncate(text.find("[[events]]").unwrap());
    }
    let text = text
        .replace("steps = 40", &format!("steps = {steps}"))
        .replace("sqp_iterations = 5 ", "sqp_iterations = 2 ")
        .replace("admm_iterations = 40 ", "admm_iterations = 10 ")
        + "\n[runtime]\ndeadline_s = 10.0\n";
    let file = dir.join("scenario.toml");
    std::fs::write(&file, text).unwrap();
    (file, dir)
}

fn launcher(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_launcher"));
    c.args(args);
    c
}

fn wait(mut child: Child, what: &str) -> std::process::ExitStatus {
    let until = Instant::now() + WATCHDOG;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > until {
            let _ = child.kill();
            panic!("{what}: watchdog expired");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `launcher run <scenario> --out <out>`.
fn run_cmd(scenario: &Path, out: &Path) -> Command {
    launcher(&[
        "run",
        scenario.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

/// The process ids the launcher recorded for its children.
fn pids(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("pids.json")).unwrap()).unwrap()
}

fn run(scenario: &Path, out: &Path, extra: &[&str]) {
    let child = run_cmd(scenario, out).args(extra).spawn().unwrap();
    let status = wait(child, "launcher run");
    assert!(
        status.success(),
        "launcher run {:?} failed: {}",
        extra,
        std::fs::read_to_string(out.join("summary.json")).unwrap_or_default()
    );
}

/// `(step, agent)` of every row.
fn rows(dir: &Path) -> Vec<(u32, u32)> {
    let text = std::fs::read_to_string(dir.join("trajectories.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let mut f = l.split(',');
            (
                f.next().unwrap().parse().unwrap(),
                f.next().unwrap().parse().unwrap(),
            )
        })
        .collect()
}

fn wait_for_steps(dir: &Path, n: usize, child: &mut Child) {
    let until = Instant::now() + WATCHDOG;
    while std::fs::read_to_string(dir.join("steps.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
        < n
    {
        assert!(Instant::now() < until, "run did not reach step {n}");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("launcher exited ({status}) before step {n}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Start the light scenario's run `<dir>/run` and wait until `at` steps are recorded;
/// returns the scenario's folder (with `scenario.toml`), the run folder and the launcher.
fn start_run(tag: &str, steps: u32, at: usize) -> (RunDir, PathBuf, Child) {
    let (file, dir) = light_scenario(tag, steps, false);
    let out = dir.join("run");
    let mut child = run_cmd(&file, &out).spawn().unwrap();
    wait_for_steps(&out, at, &mut child);
    (dir, out, child)
}

/// Send `signal` (e.g. `-9`, `-STOP`) to one process of the run.
fn signal(dir: &Path, process: &str, signal: &str) {
    let pid = pids(dir)[process].as_u64().unwrap();
    assert!(Command::new("kill")
        .args([signal, &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

/// Every survivor has a row for every step.
fn assert_survivors(dir: &Path, survivors: &[u32], steps: usize) {
    let r = rows(dir);
    for &agent in survivors {
        assert_eq!(
            r.iter().filter(|(_, a)| *a == agent).count(),
            steps,
            "survivor {agent} misses steps: {}",
            summary(dir)
        );
    }
}

/// No survivor's wait for a neighbour ran into the deadline: a survivor whose wait
/// expires abandons its step and logs it ("step abandoned"); one that learns of the
/// failure from the launcher's new topology does not. (A structural check, not a timed
/// one: how long steps take is a benchmark figure.)
fn assert_no_step_waited_out(dir: &Path, survivors: &[u32]) {
    for a in survivors {
        let log = std::fs::read_to_string(dir.join(format!("agent-{a}.log"))).unwrap();
        assert!(
            !log.contains("step abandoned"),
            "agent {a} waited out its deadline: {}",
            log.lines()
                .filter(|l| l.contains("step abandoned"))
                .collect::<Vec<_>>()
                .join("\n")
        );
    }
}

#[test]
fn processes_match_in_process_and_removal_takes_effect_works() {
    let (file, dir) = light_scenario("identical", 18, true);
    run(&file, &dir.join("mp"), &[]);
    run(&file, &dir.join("ip"), &["--in-process"]);
    let a = std::fs::read(dir.join("mp/trajectories.csv")).unwrap();
    let b = std::fs::read(dir.join("ip/trajectories.csv")).unwrap();
    assert!(a == b, "multi-process and in-process trajectories differ");
    // The active-set backend's linear-algebra work is as deterministic: the same
    // factorizations and back-substitutions in every step, in both modes.
    let work = |d: &str| -> Vec<(u64, u64)> {
        summary(&dir.join(d))["per_step"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let n = |k: &str| r[k].as_u64().unwrap();
                (n("kkt_factorizations"), n("kkt_solves"))
            })
            .collect()
    };
    let (wm, wi) = (work("mp"), work("ip"));
    assert_eq!(wm, wi, "the two modes did different linear algebra");
    assert!(
        wm.iter().all(|&(f, s)| f > 0 && s > 0),
        "a step without factorizations or back-substitutions: {wm:?}"
    );
    let r = rows(&dir.join("mp"));
    for agent in [2, 4] {
        assert_eq!(
            r.iter().filter(|(_, a)| *a == agent).map(|(s, _)| *s).max(),
            Some(14),
            "agent {agent} has rows after its removal at 15"
        );
    }
    for agent in [1, 3, 5] {
        assert_eq!(
            r.iter().filter(|(_, a)| *a == agent).count(),
            18,
            "agent {agent} misses steps"
        );
    }
    let s = summary(&dir.join("mp"));
    assert_eq!(s["events"][0]["step"], 15);
    assert_eq!(s["steps_done"], 18);
}

#[test]
fn sigkill_of_an_agent_is_survived_works() {
    let (_dir, out, child) = start_run("kill", 12, 4);
    signal(&out, "agent-3", "-9");
    let status = wait(child, "launcher run with a killed agent");
    assert!(
        status.success(),
        "{}",
        std::fs::read_to_string(out.join("summary.json")).unwrap_or_default()
    );
    let s = summary(&out);
    let f = &s["failures"][0];
    assert_eq!(f["agent"], 3, "summary names the failure: {s}");
    let failed_at = f["step"].as_u64().unwrap() as u32;
    assert_survivors(&out, &[1, 2, 4, 5], 12);
    assert!(rows(&out)
        .iter()
        .filter(|(_, a)| *a == 3)
        .all(|(st, _)| *st < failed_at + 1));
    assert_no_step_waited_out(&out, &[1, 2, 4, 5]);
}

#[test]
fn remove_command_on_a_live_run_works() {
    // Forty steps: the three launcher commands below take a few hundred milliseconds,
    // which at 25 ms a step were most of a ten-step run (the removal landed at step 6-8).
    let (dir, out, child) = start_run("remove", 40, 3);
    let file = dir.join("scenario.toml");
    // An agent the run does not have is refused at once, naming it.
    let bad = launcher(&["remove", "--run", out.to_str().unwrap(), "99"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("no agent 99"),
        "{err}"
    );
    // A second run into the same folder is refused while this one holds it.
    let twin = run_cmd(&file, &out).output().unwrap();
    let err = String::from_utf8_lossy(&twin.stderr);
    assert!(!twin.status.success() && err.contains("in use"), "{err}");
    let rm = launcher(&["remove", "--run", out.to_str().unwrap(), "5"])
        .spawn()
        .unwrap();
    assert!(wait(rm, "launcher remove").success());
    assert!(wait(child, "launcher run").success());
    let s = summary(&out);
    let ev = s["events"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["kind"] == "remove (command)")
        .expect("command removal recorded");
    let from = ev["step"].as_u64().unwrap() as u32;
    let r = rows(&out);
    assert!(r.iter().filter(|(_, a)| *a == 5).all(|(st, _)| *st < from));
    assert_eq!(r.iter().filter(|(_, a)| *a == 1).count(), 40);
}

#[test]
fn concurrent_runs_are_identical_works() {
    let (file, dir) = light_scenario("twins", 5, false);
    let a = run_cmd(&file, &dir.join("a")).spawn().unwrap();
    let b = run_cmd(&file, &dir.join("b")).spawn().unwrap();
    assert!(wait(a, "run a").success());
    assert!(wait(b, "run b").success());
    assert!(
        std::fs::read(dir.join("a/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("b/trajectories.csv")).unwrap()
    );
}

#[test]
fn traffic_table_lists_graph_edges_works() {
    let (file, dir) = light_scenario("traffic", 3, false);
    let out = dir.join("run");
    let child = run_cmd(&file, &out)
        .env("RUST_LOG", "info,traffic=debug")
        .spawn()
        .unwrap();
    assert!(wait(child, "launcher run").success());
    let o = launcher(&["traffic", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success());
    let table = String::from_utf8(o.stdout).unwrap();
    let edge = |a: &str, b: &str, k: &str| {
        table
            .lines()
            .any(|l| l.split_whitespace().take(3).eq([a, b, k]))
    };
    // The chain 1-2-3-4-5: agent 3's copy of 2's output has a holder it does not hear
    // (agent 1), so 2 replies to 3 with its averages; the end agent 1 hears every holder
    // of what it holds and owes no reply, so 2's averages reach it inside 2's proposal
    // (it still receives 2's replies to 3: a service's subscribers get all it publishes).
    assert!(
        edge("agent-1", "agent-2", "Proposal")
            && edge("agent-2", "agent-1", "Proposal")
            && edge("agent-2", "agent-3", "Consensus")
            && edge("agent-3", "agent-2", "Consensus"),
        "{table}"
    );
    assert!(!edge("agent-1", "agent-2", "Consensus"), "{table}");
    assert!(edge("plant", "agent-3", "Measurement"), "{table}");
    // Only graph neighbours talk on the data plane.
    for kind in ["Proposal", "Consensus", "Plan"] {
        assert!(!edge("agent-1", "agent-3", kind), "{table}");
    }
}

#[test]
fn children_of_a_killed_launcher_exit_works() {
    let (_dir, out, mut child) = start_run("orphans", 200, 2);
    let pids = pids(&out);
    child.kill().unwrap(); // SIGKILL: no chance to clean up
    child.wait().unwrap();
    let until = Instant::now() + Duration::from_secs(40);
    for (name, pid) in pids.as_object().unwrap() {
        let pid = pid.as_u64().unwrap().to_string();
        while Path::new(&format!("/proc/{pid}")).exists()
            && !std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .unwrap_or_default()
                .contains(") Z ")
        {
            assert!(
                Instant::now() < until,
                "{name} (pid {pid}) still runs after its launcher was killed"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// The acceptance check on the file itself (40 steps each way, about three minutes).
#[test]
#[ignore = "long: scenarios/satellites_short.toml in full, both modes"]
fn satellites_short_file_is_bit_identical_works() {
    let dir = RunDir::new("proc-short");
    let file = root().join("scenarios/satellites_short.toml");
    run(&file, &dir.join("mp"), &[]);
    run(&file, &dir.join("ip"), &["--in-process"]);
    assert!(
        std::fs::read(dir.join("mp/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("ip/trajectories.csv")).unwrap()
    );
}

/// The narrow path's short variant (two agents sharing their predicted states, coupling
/// rows) as processes is bit-identical to the in-process run; then a kill -9 of agent 2
/// leaves agent 1 to finish alone, with no copies and no coupling rows.
#[test]
fn narrow_path_processes_match_in_process_and_survive_a_kill_works() {
    let dir = RunDir::new("proc-np");
    let file = root().join("scenarios/narrow_path_short.toml");
    run(&file, &dir.join("mp"), &[]);
    run(&file, &dir.join("ip"), &["--in-process"]);
    assert!(
        std::fs::read(dir.join("mp/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("ip/trajectories.csv")).unwrap(),
        "multi-process and in-process narrow-path trajectories differ"
    );
    let out = dir.join("kill");
    let mut child = run_cmd(&file, &out).spawn().unwrap();
    wait_for_steps(&out, 4, &mut child);
    signal(&out, "agent-2", "-9");
    let status = wait(child, "narrow path with a killed agent");
    assert!(status.success(), "{}", summary(&out));
    let s = summary(&out);
    assert_eq!(s["failures"][0]["agent"], 2, "the kill is recorded: {s}");
    let failed_at = s["failures"][0]["step"].as_u64().unwrap() as u32;
    assert_survivors(&out, &[1], 15);
    assert!(
        rows(&out)
            .iter()
            .filter(|(_, a)| *a == 2)
            .all(|(st, _)| *st < failed_at),
        "agent 2 has rows after its failure at step {failed_at}"
    );
}

/// The quadrotors' task switch as a runtime event: the launcher announces it, every agent
/// process rebuilds its problem in place (no process restarts: the same pids), and the
/// trajectories are bit-identical to the in-process run. A kill -9 after the switch is
/// survived in the second phase.
#[test]
fn quadrotor_task_switch_in_processes_matches_in_process_works() {
    let dir = RunDir::new("proc-qr");
    let file = root().join("scenarios/quadrotors_short.toml");
    run(&file, &dir.join("mp"), &[]);
    run(&file, &dir.join("ip"), &["--in-process"]);
    assert!(
        std::fs::read(dir.join("mp/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("ip/trajectories.csv")).unwrap(),
        "multi-process and in-process quadrotor trajectories differ"
    );
    let s = summary(&dir.join("mp"));
    assert_eq!(s["events"][0]["kind"], "switch_task", "{s}");
    assert_eq!(s["events"][0]["step"], 4);
    assert!(s["failures"].as_array().unwrap().is_empty(), "{s}");
    for a in 1..=4 {
        let log = std::fs::read_to_string(dir.join(format!("mp/agent-{a}.log"))).unwrap();
        assert!(log.contains("switched task"), "agent {a} did not switch");
    }
    // Long enough for the kill to land in the second phase.
    let longer = dir.join("quadrotors_longer.toml");
    let text = std::fs::read_to_string(&file).unwrap();
    std::fs::write(&longer, text.replacen("steps = 8 ", "steps = 40 ", 1)).unwrap();
    let out = dir.join("kill");
    let mut child = run_cmd(&longer, &out).spawn().unwrap();
    wait_for_steps(&out, 6, &mut child);
    signal(&out, "agent-3", "-9");
    let status = wait(child, "quadrotors with a killed agent");
    assert!(status.success(), "{}", summary(&out));
    let s = summary(&out);
    assert_eq!(s["failures"][0]["agent"], 3, "the kill is recorded: {s}");
    assert!(s["failures"][0]["step"].as_u64().unwrap() >= 5, "{s}");
    assert_survivors(&out, &[1, 2, 4], 40);

    // A kill while the switch is announced but not in force (during step 3; the first
    // phase's steps are slowed to the paper's iterations so that the kill lands there):
    // the new topology outranks the switch's epoch, so the launcher announces the switch
    // again, and the survivors still switch at step 4.
    let pending = dir.join("quadrotors_pending.toml");
    let text = text
        .replacen("sqp_iterations = 3 ", "sqp_iterations = 10 ", 1)
        .replacen("admm_iterations = 10 ", "admm_iterations = 55 ", 1)
        .replacen("steps = 8 ", "steps = 12 ", 1);
    std::fs::write(&pending, text).unwrap();
    let out = dir.join("pending");
    let mut child = run_cmd(&pending, &out).spawn().unwrap();
    wait_for_steps(&out, 3, &mut child);
    signal(&out, "agent-2", "-9");
    let status = wait(child, "quadrotors with a kill before the switch");
    assert!(status.success(), "{}", summary(&out));
    let s = summary(&out);
    assert_eq!(s["failures"][0]["agent"], 2, "the kill is recorded: {s}");
    assert_survivors(&out, &[1, 3, 4], 12);
    for a in [1, 3, 4] {
        let log = std::fs::read_to_string(out.join(format!("agent-{a}.log"))).unwrap();
        assert!(log.contains("switched task"), "agent {a} did not switch");
    }
}

/// 40 agents as processes (more than the 31 that iceoryx2's old fixed per-service limits
/// allowed; the limits now follow from the scenario): a chain of the light satellites,
/// two steps, bit-identical to the in-process run.
#[test]
fn forty_agents_as_processes_works() {
    let (file, dir) = light_scenario("forty", 2, false);
    let base = dyncoop_protocol::Scenario::load(&file).unwrap();
    let chain = dyncoop_launcher::bench::chain(&base, 40).unwrap();
    let file = dir.join("chain.toml");
    std::fs::write(&file, chain.to_toml()).unwrap();
    run(&file, &dir.join("mp"), &[]);
    run(&file, &dir.join("ip"), &["--in-process"]);
    assert_eq!(rows(&dir.join("mp")).len(), 80);
    assert!(
        std::fs::read(dir.join("mp/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("ip/trajectories.csv")).unwrap(),
        "multi-process and in-process trajectories of 40 agents differ"
    );
}

/// `--record` writes `traffic.mcap`, which the `mcap` crate reads back with the expected
/// counts: per step of the five-satellite chain, each agent sends its plan once and the
/// 8 ends of the 4 links receive one each; the plant sends one measurement, which each
/// agent receives; the plant's measurements become one `/states` message per agent and
/// step. Recording does not change the trajectories.
#[test]
fn recording_writes_a_readable_mcap_works() {
    let (file, dir) = light_scenario("record", 3, false);
    run(&file, &dir.join("plain"), &[]);
    run(&file, &dir.join("rec"), &["--record"]);
    assert!(
        std::fs::read(dir.join("plain/trajectories.csv")).unwrap()
            == std::fs::read(dir.join("rec/trajectories.csv")).unwrap(),
        "recording changed the trajectories"
    );
    assert!(
        !dir.join("rec/traffic").exists(),
        "the per-process records are merged"
    );
    let bytes = std::fs::read(dir.join("rec/traffic.mcap")).unwrap();
    let mut count: std::collections::BTreeMap<(String, String), usize> = Default::default();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        let body: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        // Receives by agents only: the plant and the launcher hear every agent too.
        let by_agent = body["process"]
            .as_str()
            .is_some_and(|p| p.starts_with("agent-"));
        let direction = match body["direction"].as_str() {
            Some("recv") if !by_agent => continue,
            d => d.unwrap_or("").to_string(),
        };
        *count.entry((topic, direction)).or_default() += 1;
    }
    let n = |topic: &str, dir: &str| count.get(&(topic.into(), dir.into())).copied().unwrap_or(0);
    let steps = 3;
    assert_eq!(n("/plan", "send"), 5 * steps, "{count:?}");
    assert_eq!(n("/plan", "recv"), 8 * steps, "{count:?}");
    // Every proposal goes to one owner, but all the sender's neighbours receive it.
    assert!(
        n("/proposal", "send") > 0 && n("/consensus", "send") > 0,
        "{count:?}"
    );
    assert_eq!(n("/states", ""), 5 * steps, "{count:?}");
    assert_eq!(n("/measurement", "send"), steps, "{count:?}");
    assert_eq!(n("/actuation", "send"), 5 * steps, "{count:?}");
    // Agents hear their neighbours' actuations too (the service is shared).
    assert_eq!(n("/actuation", "recv"), 8 * steps, "{count:?}");
    assert_eq!(n("/measurement", "recv"), 5 * steps, "{count:?}");

    // Replay: each agent alone, from what it received, sends what it sent.
    for agent in ["1", "3"] {
        let out = launcher(&[
            "replay",
            dir.join("rec").to_str().unwrap(),
            "--agent",
            agent,
        ])
        .output()
        .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "replay of {agent}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(text.contains("bit-identical"), "{text}");
    }
    // A different problem (another ADMM penalty) is caught at its first message.
    let scenario = dir.join("rec/scenario.toml");
    let text = std::fs::read_to_string(&scenario).unwrap();
    std::fs::write(
        &scenario,
        text.replacen("admm_penalty = 2.0", "admm_penalty = 2.5", 1),
    )
    .unwrap();
    let out = launcher(&["replay", dir.join("rec").to_str().unwrap(), "--agent", "3"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("differs from the recorded one"),
        "{err}"
    );
}

/// A local process that finds the run's services and speaks on them in others' names.
/// Knowing the run's secret (the same user can read `run.secret`), a second publisher on
/// the plant's service sends malformed measurements and an actuation in agent 1's name;
/// one on agent 2's service sends Shutdown to everyone and a one-input actuation. Without
/// the secret, one on the launcher's service sends Shutdown. Everything it sends is
/// dropped, and the run's trajectories are bit-identical to an undisturbed run.
#[test]
fn hostile_messages_are_dropped_works() {
    use dyncoop_protocol::transport::{parse_secret, Endpoint, RunNamespace};
    use dyncoop_protocol::{Actuation, Control, Measurement, Message, Payload, ProcessName};
    // Sixty steps (1.5 s at 25 ms a step): the attacker's connections take up to 0.7 s to
    // open on a loaded machine, and the attack must still cover many steps.
    const STEPS: u32 = 60;
    let (file, dir) = light_scenario("hostile", STEPS, false);
    run(&file, &dir.join("clean"), &[]);
    let out = dir.join("attacked");
    let mut child = run_cmd(&file, &out).spawn().unwrap();
    // The attacker's endpoints are opened while the agents start, not after the first
    // steps: opening eighteen connections can take longer than this run's remaining
    // steps (CI once saw 6 rounds). Not before `pids.json` either: until the children
    // are spawned the launcher may still clear the run's namespace.
    let started = Instant::now();
    while serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(out.join("pids.json")).unwrap_or_default(),
    )
    .is_err()
    {
        assert!(
            started.elapsed() < WATCHDOG,
            "the run never spawned its agents"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("launcher exited ({status}) before spawning its agents");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let run_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    let run_id = run_json["run"].as_u64().unwrap();
    let secret = std::fs::read_to_string(out.join("run.secret")).unwrap();
    let secret = parse_secret(&secret).unwrap();
    let agents: Vec<ProcessName> = (1..=5).map(ProcessName::Agent).collect();
    let stranger =
        RunNamespace::for_scenario(run_id, &dyncoop_protocol::Scenario::load(&file).unwrap());
    let ns = stranger.clone().with_secret(secret);
    let mut fake_plant = Endpoint::new(&ns, ProcessName::Plant).unwrap();
    let mut fake_agent = Endpoint::new(&ns, ProcessName::Agent(2)).unwrap();
    let mut fake_launcher = Endpoint::new(&stranger, ProcessName::Launcher).unwrap();
    for &a in &agents {
        fake_plant.connect(a).unwrap();
        fake_agent.connect(a).unwrap();
        fake_launcher.connect(a).unwrap();
    }
    fake_launcher.connect(ProcessName::Plant).unwrap();
    fake_plant.connect(ProcessName::Plant).unwrap();
    fake_agent.connect(ProcessName::Plant).unwrap();
    let opened = started.elapsed();
    wait_for_steps(&out, 2, &mut child);
    let act = |input: Vec<f64>| Actuation {
        input,
        stats: Default::default(),
    };
    // Attack every step, with the steps under way and next, until two are left: the
    // attacker's endpoints are closed before the launcher removes the run's shared memory
    // at its end (closed after, iceoryx2 warns about every file gone).
    let attack = Instant::now();
    let mut sent = 0;
    loop {
        assert!(started.elapsed() < WATCHDOG, "attacked run did not end");
        let done = std::fs::read_to_string(out.join("steps.jsonl"))
            .map(|t| t.lines().count() as u32)
            .unwrap_or(0);
        if done + 2 >= STEPS || child.try_wait().unwrap().is_some() {
            break;
        }
        for step in [done, done + 1] {
            let short = Measurement {
                states: (1..=5).map(|a| (a, vec![1.0, 2.0, 3.0])).collect(),
            };
            let nan = Measurement {
                states: (1..=5).map(|a| (a, vec![f64::NAN; 4])).collect(),
            };
            for m in [short, nan] {
                let msg = Message::control(run_id, 0, 0, step, Payload::Measurement(m));
                fake_plant.send(&msg, &agents).unwrap();
            }
            let forged =
                Message::control(run_id, 1, 0, step, Payload::Actuation(act(vec![0.2; 2])));
            fake_plant.send(&forged, &[ProcessName::Plant]).unwrap();
            let stop = Message::control(run_id, 2, 0, step, Payload::Control(Control::Shutdown));
            fake_agent
                .send(
                    &stop,
                    &[
                        ProcessName::Agent(1),
                        ProcessName::Agent(3),
                        ProcessName::Plant,
                    ],
                )
                .unwrap();
            let one = Message::control(run_id, 2, 0, step, Payload::Actuation(act(vec![0.1])));
            fake_agent.send(&one, &[ProcessName::Plant]).unwrap();
            let mut all = agents.clone();
            all.push(ProcessName::Plant);
            let stop = Message::control(run_id, 0, 0, step, Payload::Control(Control::Shutdown));
            fake_launcher.send(&stop, &all).unwrap();
            sent += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let attack = attack.elapsed();
    drop((fake_plant, fake_agent, fake_launcher));
    assert!(
        sent > 10,
        "the attack ran only {sent} rounds in {attack:?} (endpoints opened after {opened:?})"
    );
    assert!(wait(child, "attacked run").success());
    let s = summary(&out);
    assert_eq!(s["steps_done"], STEPS, "{s}");
    // Counted per sending service: the forged measurements and actuation on the plant's,
    // the Shutdowns and short actuation on agent 2's, the secret-less Shutdowns on the
    // launcher's.
    for service in ["plant", "agent-2", "launcher"] {
        let n = s["dropped_messages"][service].as_u64().unwrap_or(0);
        assert!(n >= sent, "{service}: {n} dropped of {sent} rounds: {s}");
    }
    assert!(
        std::fs::read(dir.join("clean/trajectories.csv")).unwrap()
            == std::fs::read(out.join("trajectories.csv")).unwrap(),
        "the attacked run's trajectories differ from the clean run's"
    );
}

/// An agent killed right after `launcher remove` named it, while its removal is still
/// pending and the step under way still needs it: a failure like any other, no hang.
#[test]
fn kill_during_a_pending_removal_is_survived_works() {
    let (_dir, out, child) = start_run("pending", 12, 4);
    // Stopped, agent 2 holds up the step under way, so its removal (from the next step)
    // is still pending when it is killed. Without the stop the removal took effect within
    // a step (25 ms), mostly before the kill.
    signal(&out, "agent-2", "-STOP");
    let rm = launcher(&["remove", "--run", out.to_str().unwrap(), "2"])
        .spawn()
        .unwrap();
    assert!(wait(rm, "launcher remove").success());
    signal(&out, "agent-2", "-9");
    let status = wait(child, "launcher run with a pending removal killed");
    assert!(status.success(), "{}", summary(&out));
    let s = summary(&out);
    assert_eq!(s["failures"][0]["agent"], 2, "the kill is a failure: {s}");
    assert_eq!(s["steps_done"], 12, "{s}");
    assert_survivors(&out, &[1, 3, 4, 5], 12);
    assert_no_step_waited_out(&out, &[1, 3, 4, 5]);
}

/// An agent that stops (SIGSTOP) without exiting is declared hung after half the
/// deadline of silence, killed, and recorded; the others finish the run without waiting
/// for the step timeout.
#[test]
fn a_hung_agent_is_killed_and_survived_works() {
    let (_dir, out, child) = start_run("hung", 10, 4);
    signal(&out, "agent-3", "-STOP");
    let status = wait(child, "launcher run with a stopped agent");
    assert!(status.success(), "{}", summary(&out));
    let s = summary(&out);
    let f = &s["failures"][0];
    assert_eq!(f["agent"], 3, "{s}");
    assert!(
        f["status"]
            .as_str()
            .unwrap()
            .contains("no message within 5 s"),
        "{s}"
    );
    assert_survivors(&out, &[1, 2, 4, 5], 10);
    assert_no_step_waited_out(&out, &[1, 2, 4, 5]);
}

/// Ctrl-C reaches the whole process group: the run ends as interrupted, with no agent
/// recorded as failed, and the steps done so far are kept.
#[test]
fn ctrl_c_to_the_group_is_an_interruption_not_a_failure_works() {
    use std::os::unix::process::CommandExt;
    let (file, dir) = light_scenario("ctrlc", 200, false);
    let out = dir.join("run");
    let mut child = run_cmd(&file, &out).process_group(0).spawn().unwrap();
    wait_for_steps(&out, 3, &mut child);
    assert!(Command::new("kill")
        .args(["-INT", "--", &format!("-{}", child.id())])
        .status()
        .unwrap()
        .success());
    let status = wait(child, "interrupted run");
    assert!(!status.success());
    let s = summary(&out);
    assert_eq!(s["failures"].as_array().unwrap().len(), 0, "{s}");
    assert!(s["error"].as_str().unwrap().contains("interrupted"), "{s}");
    assert!(s["steps_done"].as_u64().unwrap() >= 3, "{s}");
}

/// Median step time of a finished run.
fn median_step(dir: &Path) -> f64 {
    let mut t: Vec<f64> = summary(dir)["per_step"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["wall_time_s"].as_f64().unwrap())
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// The same run over Zenoh (the launcher a router on loopback, every process its client)
/// is bit-identical to shared memory, and `launcher remove` finds the router too.
#[test]
fn zenoh_transport_matches_shared_memory_works() {
    let (file, dir) = light_scenario("zenoh", 18, true);
    run(&file, &dir.join("shm"), &[]);
    run(&file, &dir.join("zenoh"), &["--transport", "zenoh"]);
    let a = std::fs::read(dir.join("shm/trajectories.csv")).unwrap();
    let b = std::fs::read(dir.join("zenoh/trajectories.csv")).unwrap();
    assert!(a == b, "Zenoh and shared-memory trajectories differ");
    assert!(dir.join("zenoh/zenoh.json").exists());
    assert_eq!(
        summary(&dir.join("zenoh"))["dropped_messages"],
        serde_json::json!({})
    );
    // A figure, not a check: the machine is shared.
    println!(
        "median step: shared memory {:.3} s, Zenoh {:.3} s",
        median_step(&dir.join("shm")),
        median_step(&dir.join("zenoh"))
    );
    // A removal on command reaches the launcher over Zenoh.
    let (file, dir) = light_scenario("zenoh-remove", 10, false);
    let out = dir.join("run");
    let mut child = run_cmd(&file, &out)
        .args(["--transport", "zenoh"])
        .spawn()
        .unwrap();
    wait_for_steps(&out, 3, &mut child);
    let ok = launcher(&["remove", "--run", out.to_str().unwrap(), "5"])
        .status()
        .unwrap();
    assert!(ok.success(), "launcher remove over Zenoh failed");
    assert!(wait(child, "launcher run over Zenoh").success());
    assert_eq!(summary(&out)["events"][0]["kind"], "remove (command)");
}

/// Start agent `id` of the live run `out` as its `remote-agents.txt` says, from a folder
/// of its own ("another host": only the scenario and the secret are copied over).
fn start_remote_agent(out: &Path, host: &Path, id: u32) -> Child {
    std::fs::create_dir_all(host).unwrap();
    for f in ["scenario.toml", "run.secret"] {
        std::fs::copy(out.join(f), host.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(out.join("remote-agents.txt")).unwrap();
    let line = text
        .lines()
        .find(|l| l.starts_with("agent ") && l.contains(&format!("--id {id} ")))
        .unwrap_or_else(|| panic!("no command for agent {id} in {text}"));
    let agent = Path::new(env!("CARGO_BIN_EXE_launcher")).with_file_name("agent");
    Command::new(agent)
        .args(line.split_whitespace().skip(1))
        .current_dir(host)
        .stderr(std::fs::File::create(host.join(format!("agent-{id}.stderr"))).unwrap())
        .spawn()
        .unwrap()
}

/// Start a Zenoh run of the light scenario that leaves `remote` (e.g. `"2,4"`) to be
/// started by hand, and wait for its `remote-agents.txt`. Returns the scenario's folder,
/// the run folder and the launcher.
fn start_with_remote(tag: &str, steps: u32, remote: &str) -> (RunDir, PathBuf, Child) {
    let (file, dir) = light_scenario(tag, steps, false);
    let out = dir.join(if remote.contains(',') { "zenoh" } else { "run" });
    let mut launch = run_cmd(&file, &out)
        .args(["--transport", "zenoh", "--remote-agents", remote])
        .spawn()
        .unwrap();
    let until = Instant::now() + WATCHDOG;
    while !out.join("remote-agents.txt").exists() {
        assert!(Instant::now() < until, "no remote-agents.txt");
        assert!(
            launch.try_wait().unwrap().is_none(),
            "launcher exited early"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    (dir, out, launch)
}

/// Two "hosts" on one machine: the launcher starts the plant and agents 1, 3, 5, and
/// agents 2 and 4 join from their own folders through the router's TCP endpoint, as on
/// another host. The run matches shared memory bit for bit. Then a remote agent killed
/// with SIGKILL is survived: its Zenoh session ends, the launcher sees its liveliness
/// token go and re-forms the topology.
#[test]
fn remote_agents_over_zenoh_match_and_a_killed_one_is_survived_works() {
    let (dir, out, launch) = start_with_remote("remote", 6, "2,4");
    run(&dir.join("scenario.toml"), &dir.join("shm"), &[]);
    let remote: Vec<Child> = [2, 4]
        .iter()
        .map(|&a| start_remote_agent(&out, &dir.join(format!("host-b-{a}")), a))
        .collect();
    assert!(wait(launch, "launcher run with remote agents").success());
    for r in remote {
        assert!(wait(r, "remote agent").success(), "a remote agent failed");
    }
    let a = std::fs::read(dir.join("shm/trajectories.csv")).unwrap();
    let b = std::fs::read(out.join("trajectories.csv")).unwrap();
    assert!(
        a == b,
        "the run with remote agents differs from shared memory"
    );

    let (dir, out, mut launch) = start_with_remote("remote-kill", 12, "3");
    let mut agent = start_remote_agent(&out, &dir.join("host-b"), 3);
    wait_for_steps(&out, 4, &mut launch);
    agent.kill().unwrap();
    let _ = agent.wait();
    assert!(wait(launch, "launcher run with a killed remote agent").success());
    let s = summary(&out);
    let f = &s["failures"][0];
    assert_eq!(f["agent"], 3, "summary names the failure: {s}");
    assert!(f["status"].as_str().unwrap().contains("Zenoh"), "{s}");
    assert_survivors(&out, &[1, 2, 4, 5], 12);
    assert_no_step_waited_out(&out, &[1, 2, 4, 5]);

    // A remote agent stops when the launcher is killed: its parent is not the launcher,
    // but the launcher's liveliness token goes with the launcher's session.
    let (dir, out, mut launch) = start_with_remote("remote-orphan", 400, "3");
    let agent = start_remote_agent(&out, &dir.join("host-b"), 3);
    wait_for_steps(&out, 2, &mut launch);
    launch.kill().unwrap();
    let _ = launch.wait();
    let status = wait(agent, "remote agent of a killed launcher");
    assert!(
        status.success(),
        "the orphaned remote agent failed: {status}"
    );
}

/// `--live`: a WebSocket client (as Foxglove is) gets the server info and the advertised
/// channels, subscribes to `/states` and `/measurement`, and receives their messages of a
/// running run, framed as the Foxglove WebSocket protocol says.
#[test]
fn live_view_serves_the_run_over_the_foxglove_websocket_protocol_works() {
    use tungstenite::client::IntoClientRequest;
    let (file, dir) = light_scenario("live", 40, false);
    let out = dir.join("run");
    let mut launch = run_cmd(&file, &out).args(["--live", "0"]).spawn().unwrap();
    let until = Instant::now() + WATCHDOG;
    let url = loop {
        if let Ok(t) = std::fs::read_to_string(out.join("live.json")) {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            break v["url"].as_str().unwrap().to_string();
        }
        assert!(Instant::now() < until, "no live.json");
        assert!(
            launch.try_wait().unwrap().is_none(),
            "launcher exited early"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut req = url.as_str().into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (mut ws, resp) = tungstenite::connect(req).unwrap();
    assert_eq!(
        resp.headers()["Sec-WebSocket-Protocol"],
        "foxglove.websocket.v1"
    );
    let text = |ws: &mut tungstenite::WebSocket<_>| -> serde_json::Value {
        match ws.read().unwrap() {
            tungstenite::Message::Text(t) => serde_json::from_str(&t).unwrap(),
            m => panic!("expected text, got {m:?}"),
        }
    };
    assert_eq!(text(&mut ws)["op"], "serverInfo");
    let adv = text(&mut ws);
    assert_eq!(adv["op"], "advertise");
    let topic_id = |topic: &str| {
        adv["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("{topic} not advertised: {adv}"))["id"]
            .as_u64()
            .unwrap()
    };
    for topic in [
        "/states",
        "/plan",
        "/proposal",
        "/consensus",
        "/measurement",
        "/control",
    ] {
        topic_id(topic);
    }
    let sub = serde_json::json!({ "op": "subscribe", "subscriptions": [
        { "id": 7, "channelId": topic_id("/states") },
        { "id": 9, "channelId": topic_id("/measurement") },
    ]});
    ws.send(tungstenite::Message::text(sub.to_string()))
        .unwrap();
    let (mut states, mut measurements) = (0, 0);
    while states < 10 || measurements < 2 {
        assert!(Instant::now() < until, "too few live messages");
        let tungstenite::Message::Binary(b) = ws.read().unwrap() else {
            continue;
        };
        assert_eq!(b[0], 0x01, "message data opcode");
        let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
        let body: serde_json::Value = serde_json::from_slice(&b[13..]).unwrap();
        match sub {
            7 => {
                assert!(body["state"]["theta"].is_number(), "{body}");
                states += 1;
            }
            9 => {
                assert_eq!(body["kind"], "measurement");
                measurements += 1;
            }
            s => panic!("message for subscription {s}"),
        }
    }
    drop(ws);
    assert!(wait(launch, "launcher run --live").success());
}
