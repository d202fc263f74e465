//! Every scenario in `scenarios/` loads; every file in `scenarios/invalid/` is rejected with
//! an error that names the field given in its `# expect-error:` line.

use dyncoop_protocol::Scenario;
use std::path::Path;

fn dir(sub: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(sub)
}

fn toml_files(d: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn valid_scenarios_load_works() {
    let files = toml_files(&dir(""));
    assert!(files.len() >= 2);
    for f in files {
        let s = Scenario::load(&f).unwrap_or_else(|e| panic!("{e}"));
        // The resolved form written into run folders reads back to the same scenario.
        assert_eq!(
            Scenario::parse(&s.to_toml(), "resolved").unwrap(),
            s,
            "{}",
            f.display()
        );
    }
}

#[test]
fn invalid_scenarios_name_the_field_works() {
    let files = toml_files(&dir("invalid"));
    assert!(files.len() >= 10, "at least ten invalid cases");
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        let expect = text
            .lines()
            .next()
            .and_then(|l| l.strip_prefix("# expect-error: "))
            .unwrap_or_else(|| panic!("{}: no expect-error line", f.display()))
            .trim();
        let err = Scenario::load(&f)
            .expect_err(&format!("{} should be rejected", f.display()))
            .to_string();
        assert!(
            err.contains(expect),
            "{}: error {err:?} does not name {expect:?}",
            f.display()
        );
        assert!(
            err.contains(&f.display().to_string()),
            "error names the file: {err}"
        );
    }
}

#[test]
fn deorbit_reconnects_the_chain_works() {
    let s = Scenario::load(&dir("satellites.toml")).unwrap();
    let alive = [1, 3, 5].into_iter().collect();
    assert_eq!(
        s.topology(&alive),
        vec![(1, vec![3]), (3, vec![1, 5]), (5, vec![3])]
    );
}

/// An unknown field holding a huge string is named, but the string is not echoed whole.
#[test]
fn huge_unknown_field_is_not_echoed_works() {
    let text = std::fs::read_to_string(dir("").join("satellites_short.toml")).unwrap();
    let huge = "x".repeat(5_000_000);
    let text = text.replace(
        "steps = 40",
        &format!("steps = 40\nbogus_field = \"{huge}\""),
    );
    let err = Scenario::parse(&text, "huge.toml").unwrap_err().to_string();
    assert!(
        err.contains("bogus_field"),
        "{}",
        &err[..err.len().min(500)]
    );
    assert!(err.len() < 5_000, "the error is {} bytes long", err.len());
}

/// The largest degree over the scripted topologies, which sizes the subscriber buffers:
/// the satellites' chain keeps degree 2 through the deorbit, the quadrotors' complete graph
/// has 3, a star's hub as many as it has leaves.
#[test]
fn max_degree_covers_the_scripted_topologies_works() {
    let sat = Scenario::load(&dir("satellites.toml")).unwrap();
    assert_eq!(sat.max_degree(), 2);
    let quad = Scenario::load(&dir("quadrotors.toml")).unwrap();
    assert_eq!(quad.max_degree(), 3);
    let mut wheel = sat.clone();
    wheel.edges = vec![[1, 2], [1, 3], [1, 4], [1, 5]];
    wheel.events.clear();
    assert_eq!(wheel.max_degree(), 4);
    assert_eq!(
        dyncoop_protocol::transport::buffer_for(40),
        2 * 41 + 8,
        "a complete graph of 41 needs more than the default 32"
    );
}
