//! `dexflow-example-scale-pose-v2`: the example operator at `STATE_VERSION` 2, a replacement whose
//! state the running version cannot hand over (the hot-swap tests swap to it, refused, then cold).

fn main() {
    dexflow_runtime::node_main::node_main::<dexflow_example_operator::ScalePose<2>>()
}
