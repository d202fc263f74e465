//! The agent side of dyncoop: the local problem, the decentralized SQP with inner ADMM, the
//! QP backend, cooperation tasks, and the transport the agents talk through.
//!
//! - [`problem`]: layout and assembly of agent i's local problem, warm starts, shifts;
//! - [`nlp`]: the structured NLP and its linearization (AD derivatives of the model);
//! - [`convexify`]: the authors' Hessian rule, decided by sparse inertia tests;
//! - [`qp`]: the QP backend trait and its Clarabel implementation;
//! - [`solver`]: one agent's d-SQP/ADMM over a [`transport::Transport`];
//! - [`oracle`]: the centralized SQP of the same problem, for checks;
//! - [`kinds`]: the scenario kinds (satellites, narrow path): scenario → solver pieces.
#![deny(missing_docs)]
// Index loops mirror the stage-wise math of the problem; iterator chains would hide it.
#![allow(clippy::needless_range_loop)]

pub mod active_set;
pub mod convexify;
pub mod kinds;
pub mod ldl_solve;
pub mod nlp;
pub mod oracle;
pub mod problem;
pub mod process;
pub mod qp;
pub mod solver;
pub mod sparse;
pub mod team;
pub mod terminal;
pub mod transport;
