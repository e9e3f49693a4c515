//! Full-size ATM check (tools/reference/check_full_atm.sh drives it): a full-size random ATM
//! state_dict written by the PyTorch reference as official .ckpt files, converted by
//! tools/convert_atm_checkpoint.py, must load into the `atm` preset and reproduce the
//! reference outputs within 1e-4.
//!
//! `SAMTM_FULL_ATM_DIR` holds `ckpt/` (the converted samtm checkpoint directory) and
//! `io.safetensors` (policy-case layout, see tools/reference/FIXTURES.md).

mod common;

use std::path::PathBuf;

use candle_core::Device;
use samtm_models::{Checkpoint, Preset, Variant};

#[test]
#[ignore = "needs SAMTM_FULL_ATM_DIR from tools/reference/check_full_atm.sh"]
fn full_atm() {
    let dir = PathBuf::from(std::env::var_os("SAMTM_FULL_ATM_DIR").expect("SAMTM_FULL_ATM_DIR"));
    let ckpt = ["ckpt", "checkpoint"]
        .iter()
        .map(|d| dir.join(d))
        .find(|d| d.join("config.json").exists())
        .expect("no ckpt/ or checkpoint/ with a config.json");
    let ck = Checkpoint::load(&ckpt, &Device::Cpu).expect("load converted checkpoint");
    assert_eq!(ck.config.preset, Some(Preset::Atm));
    // The dimensions are exactly the atm preset's.
    let variant = ck.config.variant;
    let policy_variant = if variant == Variant::Bc {
        Variant::Bc
    } else {
        Variant::Atm
    };
    assert_eq!(ck.config.planner, Preset::Atm.planner());
    assert_eq!(ck.config.policy, Preset::Atm.policy(policy_variant));
    let io = candle_core::safetensors::load(dir.join("io.safetensors"), &Device::Cpu).expect("io");
    common::check_policy_io("full_atm", &ck.planner, &ck.policy, &io);
}
