//! The demo's episode: a samtm-dataset episode file (read and validated by samtm-dataset) or a
//! synthetic episode of moving coloured blocks with their class-label maps.

use std::path::PathBuf;

use anyhow::{bail, Context};
use samtm_client::View;
use samtm_models::CheckpointConfig;
use samtm_shm_schemas::ViewRole;

/// Where the episode comes from.
#[derive(Debug, Clone)]
pub enum EpisodeSource {
    /// An episode file.
    File(PathBuf),
    /// Generated.
    Synthetic,
}

struct ViewData {
    role: ViewRole,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    seg: Vec<u8>,
}

/// An episode in memory, in the checkpoint's view order.
pub struct EpisodeData {
    /// Steps.
    pub steps: usize,
    views: Vec<ViewData>,
    proprio: Vec<f32>,
    proprio_dim: usize,
    actions: Option<(Vec<f32>, usize)>,
}

impl std::fmt::Debug for EpisodeData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeData")
            .field("steps", &self.steps)
            .field("views", &self.views.len())
            .finish()
    }
}

impl EpisodeData {
    /// Loads at most `max_steps` steps.
    pub fn load(
        source: &EpisodeSource,
        config: &CheckpointConfig,
        max_steps: usize,
    ) -> anyhow::Result<Self> {
        match source {
            EpisodeSource::File(path) => Self::from_file(path, config, max_steps),
            EpisodeSource::Synthetic => Ok(Self::synthetic(config, max_steps)),
        }
    }

    fn from_file(
        path: &std::path::Path,
        config: &CheckpointConfig,
        max_steps: usize,
    ) -> anyhow::Result<Self> {
        // samtm-dataset's reader: the file is validated as the trainer validates it.
        let ep = samtm_dataset::Episode::open(path)?;
        let steps = ep.num_steps().min(max_steps);
        let proprio_dim = ep.proprio_dim();
        let want: usize = config.policy.proprio_dims.iter().sum();
        if proprio_dim != want {
            bail!(
                "{}: proprio has {proprio_dim} values, the checkpoint takes {want}",
                path.display()
            );
        }
        let mut views = Vec::new();
        for spec in &config.views {
            let view = ep.view_by_name(&spec.name).with_context(|| {
                format!(
                    "{}: no view {:?}, which the checkpoint takes",
                    path.display(),
                    spec.name
                )
            })?;
            let (w, h) = (view.width(), view.height());
            views.push(ViewData {
                role: spec.role,
                width: w as u32,
                height: h as u32,
                rgb: view.rgb_all()[..steps * h * w * 3].to_vec(),
                seg: (0..steps)
                    .filter_map(|t| view.seg(t))
                    .flatten()
                    .copied()
                    .collect(),
            });
        }
        let actions = ep
            .actions_all()
            .zip(ep.action_dim())
            .map(|(all, a)| (all[..steps * a].to_vec(), a));
        Ok(Self {
            steps,
            views,
            proprio: ep.proprio_all()[..steps * proprio_dim].to_vec(),
            proprio_dim,
            actions,
        })
    }

    fn synthetic(config: &CheckpointConfig, steps: usize) -> Self {
        let (w, h) = (128usize, 128usize);
        let labels: Vec<u8> = config.sampling.quotas.iter().map(|q| q.label).collect();
        let colours = [
            [220u8, 60, 60],
            [60, 200, 80],
            [70, 90, 230],
            [230, 200, 40],
        ];
        let mut views = Vec::new();
        for (vi, spec) in config.views.iter().enumerate() {
            let mut rgb = vec![0u8; steps * w * h * 3];
            let mut seg = vec![0u8; steps * w * h];
            for t in 0..steps {
                for (ci, &label) in labels.iter().enumerate().take(colours.len()) {
                    let phase = t as f32 * 0.15 + ci as f32 * 2.1 + vi as f32;
                    let cx = (64.0 + 40.0 * phase.cos()) as usize;
                    let cy = (64.0 + 30.0 * (phase * 0.7).sin()) as usize;
                    for y in cy.saturating_sub(10)..(cy + 10).min(h) {
                        for x in cx.saturating_sub(10)..(cx + 10).min(w) {
                            let p = t * w * h + y * w + x;
                            seg[p] = label;
                            rgb[p * 3..p * 3 + 3].copy_from_slice(&colours[ci]);
                        }
                    }
                }
                for p in t * w * h..(t + 1) * w * h {
                    if seg[p] == 0 {
                        rgb[p * 3..p * 3 + 3].copy_from_slice(&[120, 120, 120]);
                    }
                }
            }
            views.push(ViewData {
                role: spec.role,
                width: w as u32,
                height: h as u32,
                rgb,
                seg,
            });
        }
        let proprio_dim: usize = config.policy.proprio_dims.iter().sum();
        let proprio = (0..steps * proprio_dim)
            .map(|i| ((i / proprio_dim) as f32 * 0.05 + (i % proprio_dim) as f32).sin() * 0.5)
            .collect();
        Self {
            steps,
            views,
            proprio,
            proprio_dim,
            actions: None,
        }
    }

    /// The views of step `t`.
    pub fn views(&self, t: usize) -> Vec<View<'_>> {
        self.views
            .iter()
            .map(|v| {
                let px = v.width as usize * v.height as usize;
                View {
                    role: v.role,
                    width: v.width,
                    height: v.height,
                    rgb: &v.rgb[t * px * 3..(t + 1) * px * 3],
                    segmentation: Some(&v.seg[t * px..(t + 1) * px]),
                }
            })
            .collect()
    }

    /// Proprio of step `t`.
    pub fn proprio(&self, t: usize) -> &[f32] {
        &self.proprio[t * self.proprio_dim..(t + 1) * self.proprio_dim]
    }

    /// Recorded action of step `t`, if the episode has actions.
    pub fn action(&self, t: usize) -> Option<&[f32]> {
        self.actions.as_ref().map(|(a, d)| &a[t * d..(t + 1) * d])
    }
}
