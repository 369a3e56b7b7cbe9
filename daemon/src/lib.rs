//! mocapd: the motion-capture daemon's library. The `mocapd` and `mocap` binaries are thin wrappers
//! over [`cli`].
//!
//! Data flow of `mocapd run` ([`run`]): device threads -> [`bus`] (bounded drop-oldest queues) ->
//! [`core`] (sans-IO frame assembly, sync health, device clock mapping) -> [`pipeline`] (engine:
//! correspondence, triangulation, tracking) -> [`take`] (the recorder) and [`evaluate`] (accuracy against
//! the simulator's truth). [`export`] turns a take into C3D and CSV. [`stream`] serves live frames over NatNet, the Qualisys RT
//! protocol, VRPN and OSC/VMC.

pub mod active_markers;
pub mod bus;
pub mod calibrate;
pub mod camera_detect;
pub mod cli;
pub mod condition;
pub mod config;
pub mod control;
pub mod convert;
pub mod core;
pub mod detect;
pub mod devices;
pub mod disk;
pub mod edit;
pub mod evaluate;
pub mod export;
pub mod freerun;
pub mod graph;
pub mod inspect;
pub mod live_skeleton;
pub mod metrics;
pub mod motion_io;
pub mod pipeline;
pub mod plot;
pub mod probe;
pub mod reconstruct;
pub mod recorder;
pub mod retarget;
pub mod run;
pub mod service;
pub mod solve;
pub mod stream;
pub mod supervisor;
pub mod take;
pub mod triangulate;
pub mod view;
