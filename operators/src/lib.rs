//! The built-in dexflow operators and the catalog that names them in graph files.
#![deny(missing_docs)]

pub mod diagnostics;
pub mod retarget;
pub mod robot;
pub mod sources;
pub mod transforms;
pub mod validate;

use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription};
use dexflow_runtime::launch::NodeLaunch;
use dexflow_runtime::operator::Operator;

macro_rules! builtin_operators {
    ($($t:ty),* $(,)?) => {
        /// Every built-in operator kind, sorted.
        pub fn kinds() -> Vec<&'static str> {
            let mut v = vec![$(<$t as Operator>::KIND),*];
            v.sort_unstable();
            v
        }

        fn describe_kind(kind: &str, config: &serde_json::Value) -> Option<Result<OperatorDescription, ConfigError>> {
            $(if kind == <$t as Operator>::KIND {
                return Some(dexflow_runtime::host::describe::<$t>(config));
            })*
            None
        }

        fn schema_of(kind: &str) -> Option<serde_json::Value> {
            $(if kind == <$t as Operator>::KIND {
                return serde_json::to_value(schemars::schema_for!(<$t as Operator>::Config)).ok();
            })*
            None
        }

        /// Runs a node of a built-in kind in this process; `None` if the kind is unknown.
        pub fn run_node(launch: NodeLaunch) -> Option<i32> {
            $(if launch.operator == <$t as Operator>::KIND {
                return Some(dexflow_runtime::node_main::run_node::<$t>(launch));
            })*
            None
        }
    };
}

builtin_operators!(
    sources::dexcap_recording::DexcapRecording,
    diagnostics::BlobSource,
    diagnostics::BlobSink,
    diagnostics::PoseSource,
    diagnostics::PoseRelay,
    diagnostics::PoseSink,
    diagnostics::Fault,
    transforms::resample::Resample,
    transforms::pointcloud::PointCloudOp,
    sources::rokoko::RokokoReceiver,
    sources::sim_rig::SimRig,
    retarget::Retarget,
    robot::policy::Policy,
    robot::control::Controller,
    robot::correction::Correction,
    robot::sim::SimBimanual,
    sources::pedal::PedalSource,
);

/// The catalog of built-in operators.
#[derive(Debug, Clone, Copy, Default)]
pub struct Builtins;

impl Catalog for Builtins {
    fn kinds(&self) -> Vec<&'static str> {
        kinds()
    }
    fn describe(
        &self,
        kind: &str,
        config: &serde_json::Value,
    ) -> Option<Result<OperatorDescription, ConfigError>> {
        describe_kind(kind, config)
    }
    fn config_schema(&self, kind: &str) -> Option<serde_json::Value> {
        schema_of(kind)
    }
}
