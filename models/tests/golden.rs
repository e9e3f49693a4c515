//! Golden tests: the candle networks against the PyTorch reference's fixtures
//! (tools/reference/FIXTURES.md), max abs difference <= 1e-4.

mod common;

use candle_core::Device;
use common::{assert_close, check_policy_case, fixture_dir, io, spec};
use samtm_models::{is_ignorable_atm_key, TrackPlanner, WeightFile};

#[test]
fn planner_matches_reference() {
    let dir = fixture_dir("planner");
    let spec = spec(&dir);
    let wf = WeightFile::open(&dir.join("weights.safetensors"), &Device::Cpu).expect("open");
    let planner = wf
        .build(|vb| TrackPlanner::new(&spec.planner, vb))
        .expect("planner");
    wf.finish(is_ignorable_atm_key).expect("no unexpected keys");
    let io = io(&dir);
    let out = planner
        .forward(&io["image"], &io["points"], &io["task"], false, true)
        .expect("forward");
    assert_close("planner tracks", &out.tracks, &io["tracks"]);
    assert_close("planner recon", &out.recon.expect("recon"), &io["recon"]);
}

#[test]
fn policy_atm_mode_matches_reference() {
    check_policy_case("policy_atm");
}

#[test]
fn policy_bc_mode_matches_reference() {
    check_policy_case("policy_bc");
}

#[test]
fn policy_chunk_head_matches_reference() {
    check_policy_case("policy_chunk");
}
