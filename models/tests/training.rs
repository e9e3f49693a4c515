//! The training path: networks built from a `VarMap` are differentiable end to end (candle's
//! fused layer-norm / softmax have no backward pass, so this guards the composed fallback),
//! and train mode really turns on masking and dropout.

mod common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use samtm_models::{PolicyWindowInput, TrackPlanner, TrackPolicy};

fn grad_norm(grads: &candle_core::backprop::GradStore, varmap: &VarMap, key: &str) -> f32 {
    let data = varmap.data().lock().expect("lock");
    let var = data.get(key).unwrap_or_else(|| panic!("no var {key}"));
    let g = grads
        .get(var.as_tensor())
        .unwrap_or_else(|| panic!("no gradient for {key}"));
    g.sqr()
        .expect("sqr")
        .sum_all()
        .expect("sum")
        .to_scalar::<f32>()
        .expect("scalar")
}

#[test]
fn planner_trains_through_every_part() {
    let spec = common::spec(&common::fixture_dir("planner"));
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let planner = TrackPlanner::new(
        &spec.planner,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )
    .expect("planner");
    let s = spec.planner.image_size;
    let image = (Tensor::rand(0f32, 1f32, (2, 3, s, s), &dev).expect("img") * 255.0).expect("x");
    let points = Tensor::rand(0f32, 1f32, (2, 5, 2), &dev).expect("pts");
    let task = Tensor::randn(0f32, 1f32, (2, spec.planner.task_dim), &dev).expect("task");
    let out = planner
        .forward(&image, &points, &task, true, true)
        .expect("forward");
    assert_eq!(out.tracks.dims(), &[2, spec.planner.horizon, 5, 2]);
    let mask = out.patch_mask.expect("train mode masks patches");
    let frac = mask.mean_all().expect("m").to_scalar::<f32>().expect("s");
    assert!(frac > 0.0 && frac < 1.0, "mask fraction {frac}");
    let target = planner.target_patches(&image).expect("target");
    let loss = ((out.tracks.sqr().expect("sq").mean_all().expect("m") * 10.0).expect("x")
        + (out.recon.expect("recon") - target)
            .expect("d")
            .sqr()
            .expect("sq")
            .mean_all()
            .expect("m"))
    .expect("loss");
    let grads = loss.backward().expect("backward");
    for key in [
        "transformer.layers.0.0.norm.gamma",
        "transformer.layers.0.0.to_q.weight",
        "transformer.layers.0.0.to_kv.weight",
        "transformer.layers.1.1.net.0.weight",
        "track_proj_encoder.conv.weight",
        "track_embed",
        "img_proj_encoder.proj.weight",
        "mask_token",
        "language_encoder.projection.0.weight",
    ] {
        assert!(
            grad_norm(&grads, &varmap, key) > 0.0,
            "zero gradient for {key}"
        );
    }
    // The zero LayerNorm bias is a fixed buffer, not a parameter.
    assert!(!varmap
        .data()
        .lock()
        .expect("lock")
        .contains_key("transformer.layers.0.0.norm.beta"));
    // Eval mode is deterministic; train mode (dropout, masking) is not.
    let a = planner
        .forward(&image, &points, &task, false, false)
        .expect("a");
    let b = planner
        .forward(&image, &points, &task, false, false)
        .expect("b");
    assert_eq!(common::max_abs_diff(&a.tracks, &b.tracks), 0.0);
    let c = planner
        .forward(&image, &points, &task, true, false)
        .expect("c");
    assert!(common::max_abs_diff(&a.tracks, &c.tracks) > 0.0);
}

#[test]
fn policy_window_trains_through_every_part() {
    let spec = common::spec(&common::fixture_dir("policy_bc"));
    let cfg = spec.policy.expect("policy");
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let policy =
        TrackPolicy::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("policy");
    let (b, w, s) = (2, cfg.window, cfg.image_size);
    let images: Vec<Tensor> = (0..cfg.num_views)
        .map(|_| {
            (Tensor::rand(0f32, 1f32, (b, w, 3, s, s), &dev).expect("img") * 255.0).expect("x")
        })
        .collect();
    let tracks: Vec<Tensor> = (0..cfg.num_views)
        .map(|v| {
            Tensor::rand(
                0f32,
                1f32,
                (b, w, cfg.horizon, cfg.points_of_view(v), 2),
                &dev,
            )
            .expect("tracks")
        })
        .collect();
    let proprio: Vec<Tensor> = cfg
        .proprio_dims
        .iter()
        .map(|&d| Tensor::randn(0f32, 1f32, (b, w, d), &dev).expect("p"))
        .collect();
    let task = Tensor::randn(0f32, 1f32, (b, cfg.task_dim), &dev).expect("task");
    let out = policy
        .forward_window(
            &PolicyWindowInput {
                images: &images,
                tracks: &tracks,
                proprio: &proprio,
                prev_proprio: &[],
                task: &task,
            },
            true,
        )
        .expect("forward");
    assert_eq!(out.dims(), &[b, w, cfg.chunk, cfg.action_dim]);
    let loss = out.sqr().expect("sq").mean_all().expect("m");
    let grads = loss.backward().expect("backward");
    for key in [
        "image_encoders.0.conv.0.weight",
        "image_encoders.1.proj.weight",
        "image_encoders.0.bn.weight",
        "spatial_transformer.layers.0.0.norm.weight",
        "spatial_transformer.layers.1.1.qkv.weight",
        "temporal_transformer.layers.0.1.qkv.weight",
        "modality_embed",
        "spatial_token",
        "action_cls_token",
        "language_encoder_spatial.projection.0.weight",
        "language_encoder_temporal.projection.0.weight",
        "extra_encoder.encoders.1.0.weight",
        "policy_head.net.4.weight",
    ] {
        assert!(
            grad_norm(&grads, &varmap, key) > 0.0,
            "zero gradient for {key}"
        );
    }
}
