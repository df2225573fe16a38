//! `dexflow-example-scale-pose`: see the crate documentation.

fn main() {
    dexflow_runtime::node_main::node_main::<dexflow_example_operator::ScalePose<1>>()
}
