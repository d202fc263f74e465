//! The wire bytes and the recorded JSON of one message of every payload variant, pinned:
//! a change of the encoding, a field's order or the version shows up here first, and
//! layout changes of the crate (moving types between modules) must leave them alone.

use dyncoop_protocol::{
    decode, encode, Actuation, Consensus, Control, Header, Measurement, Message, Payload, Plan,
    Proposal, StepStats, TopologyCause, PROTOCOL_VERSION,
};

fn header(sender: u32) -> Header {
    Header {
        version: PROTOCOL_VERSION,
        run: 0x0123_4567_89ab_cdef,
        sender,
        epoch: 2,
        step: 17,
        outer: 3,
        inner: 41,
        sent_at_us: 1_700_000_000_123_456,
    }
}

/// One message per payload variant (and per control variant).
fn samples() -> Vec<Message> {
    let payloads = vec![
        Payload::Proposal(Proposal {
            to: 2,
            values: vec![0.1, -2.5e-7, f64::MAX],
        }),
        Payload::Consensus(Consensus {
            values: vec![1.0, -0.0],
        }),
        Payload::Plan(Plan {
            cooperation_output: vec![0.5, 1.5],
            predicted_states: vec![3.25],
            parameters: vec![],
        }),
        Payload::Measurement(Measurement {
            states: vec![(1, vec![0.0, 1.0]), (3, vec![-1.0])],
        }),
        Payload::Actuation(Actuation {
            input: vec![0.25, -0.75],
            stats: StepStats {
                cost: [1.0, 2.0, 3.0],
                qp_solves: 4,
                qp_fallbacks: 1,
                qp_backend_fallbacks: 2,
                qp_iterations: 99,
                dropped_curvature: 1,
                wall_time: 0.5,
                wait_time: 0.125,
                qp_time: 0.25,
                linearize_time: 0.0625,
                task_parameters: vec![2.0],
                dropped: [("agent-2".to_string(), 3)].into(),
                kkt_factorizations: 7,
                kkt_solves: 11,
            },
        }),
        Payload::Control(Control::Topology {
            epoch: 2,
            from_step: 17,
            neighbours: vec![(1, vec![3]), (3, vec![1])],
            cause: TopologyCause::Command,
        }),
        Payload::Control(Control::SwitchTask {
            epoch: 3,
            from_step: 20,
            phase: 1,
        }),
        Payload::Control(Control::Shutdown),
        Payload::Ready,
        Payload::Finished {
            error: Some("boom".into()),
        },
        Payload::RemoveRequest { agents: vec![2, 4] },
        Payload::Alive,
    ];
    payloads
        .into_iter()
        .enumerate()
        .map(|(k, payload)| Message {
            header: header(k as u32),
            payload,
        })
        .collect()
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The encoding of [`samples`], as this layout (version 5) produced it.
const BYTES: [&str; 12] = [
    "4443050005fdefcdab89674523010002110329fd40222018240a06000002039a9999999999b93f8dedb5a0f7c690beffffffffffffef7f",
    "4443050005fdefcdab89674523010102110329fd40222018240a06000102000000000000f03f0000000000000080",
    "4443050005fdefcdab89674523010202110329fd40222018240a06000202000000000000e03f000000000000f83f010000000000000a4000",
    "4443050005fdefcdab89674523010302110329fd40222018240a0600030201020000000000000000000000000000f03f0301000000000000f0bf",
    "4443050005fdefcdab89674523010402110329fd40222018240a06000402000000000000d03f000000000000e8bf000000000000f03f000000000000004000000000000008400401026301000000000000e03f000000000000c03f000000000000d03f000000000000b03f01000000000000004001076167656e742d3203070b",
    "4443050005fdefcdab89674523010502110329fd40222018240a0600050002110201010303010102",
    "4443050005fdefcdab89674523010602110329fd40222018240a06000501031401",
    "4443050005fdefcdab89674523010702110329fd40222018240a06000502",
    "4443050005fdefcdab89674523010802110329fd40222018240a060006",
    "4443050005fdefcdab89674523010902110329fd40222018240a0600070104626f6f6d",
    "4443050005fdefcdab89674523010a02110329fd40222018240a060008020204",
    "4443050005fdefcdab89674523010b02110329fd40222018240a060009",
];

/// The JSON of [`samples`] as the traffic records and `traffic.mcap` hold it.
const JSON: [&str; 12] = [
    r#"{"header":{"version":5,"run":81985529216486895,"sender":0,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Proposal":{"to":2,"values":[0.1,-2.5e-7,1.7976931348623157e+308]}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":1,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Consensus":{"values":[1.0,-0.0]}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":2,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Plan":{"cooperation_output":[0.5,1.5],"predicted_states":[3.25],"parameters":[]}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":3,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Measurement":{"states":[[1,[0.0,1.0]],[3,[-1.0]]]}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":4,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Actuation":{"input":[0.25,-0.75],"stats":{"cost":[1.0,2.0,3.0],"qp_solves":4,"qp_fallbacks":1,"qp_backend_fallbacks":2,"qp_iterations":99,"dropped_curvature":1,"wall_time":0.5,"wait_time":0.125,"qp_time":0.25,"linearize_time":0.0625,"task_parameters":[2.0],"dropped":{"agent-2":3},"kkt_factorizations":7,"kkt_solves":11}}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":5,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Control":{"Topology":{"epoch":2,"from_step":17,"neighbours":[[1,[3]],[3,[1]]],"cause":"Command"}}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":6,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Control":{"SwitchTask":{"epoch":3,"from_step":20,"phase":1}}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":7,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Control":"Shutdown"}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":8,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":"Ready"}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":9,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"Finished":{"error":"boom"}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":10,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":{"RemoveRequest":{"agents":[2,4]}}}"#,
    r#"{"header":{"version":5,"run":81985529216486895,"sender":11,"epoch":2,"step":17,"outer":3,"inner":41,"sent_at_us":1700000000123456},"payload":"Alive"}"#,
];

#[test]
fn every_payload_encodes_to_its_pinned_bytes_works() {
    let got: Vec<String> = samples().iter().map(|m| hex(&encode(m))).collect();
    assert_eq!(got, BYTES, "the wire bytes changed; now:\n{got:#?}");
    for m in samples() {
        assert_eq!(decode(&encode(&m)).unwrap(), m);
    }
}

#[test]
fn every_payload_records_as_its_pinned_json_works() {
    let got: Vec<String> = samples()
        .iter()
        .map(|m| serde_json::to_string(m).unwrap())
        .collect();
    assert_eq!(got, JSON, "the recorded JSON changed; now:\n{got:#?}");
}
