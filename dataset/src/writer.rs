//! `EpisodeWriter`: builds an episode step by step and writes it atomically.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use tracing::debug_span;

use crate::error::WriteError;
use crate::meta::{EpisodeMeta, FORMAT_NAME, FORMAT_VERSION};
use crate::names;
use crate::reader::Episode;

/// One view's data at one step.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// (H, W, 3) RGB.
    pub rgb: &'a [u8],
    /// (H, W) class labels.
    pub seg: &'a [u8],
    /// (P, 2) interleaved normalised track points.
    pub points: &'a [f32],
    /// (P) visibility flags, 0/1.
    pub visible: &'a [u8],
}

#[derive(Debug, Default)]
struct ViewBuf {
    rgb: Vec<u8>,
    seg: Vec<u8>,
    points: Vec<f32>,
    visible: Vec<u8>,
    class: Vec<u8>,
}

/// Accumulates steps in memory; [`EpisodeWriter::finish`] writes the file.
#[derive(Debug)]
pub struct EpisodeWriter {
    meta: EpisodeMeta,
    views: Vec<ViewBuf>,
    proprio: Vec<f32>,
    actions: Vec<f32>,
    task_embedding: Option<Vec<f32>>,
    steps: usize,
}

impl EpisodeWriter {
    /// `track_classes[v]` is the class label of each tracked point of view `v` (fixes P).
    /// `meta.num_steps` is set by `finish`.
    pub fn new(meta: EpisodeMeta, track_classes: Vec<Vec<u8>>) -> Result<Self, WriteError> {
        if track_classes.len() != meta.views.len() {
            return Err(WriteError::TrackClassViews {
                got: track_classes.len(),
                expected: meta.views.len(),
            });
        }
        let views = track_classes
            .into_iter()
            .map(|class| ViewBuf {
                class,
                ..ViewBuf::default()
            })
            .collect();
        Ok(Self {
            meta,
            views,
            proprio: Vec::new(),
            actions: Vec::new(),
            task_embedding: None,
            steps: 0,
        })
    }

    /// Steps pushed so far.
    pub fn num_steps(&self) -> usize {
        self.steps
    }

    /// Stores a task embedding (E floats).
    pub fn set_task_embedding(&mut self, embedding: Vec<f32>) {
        self.task_embedding = Some(embedding);
    }

    /// Appends one step: a frame per view (meta order), proprio (D), and the action taken
    /// after this observation (A; required exactly when `meta.action_space` is set).
    pub fn push_step(
        &mut self,
        frames: &[Frame<'_>],
        proprio: &[f32],
        action: Option<&[f32]>,
    ) -> Result<(), WriteError> {
        if frames.len() != self.views.len() {
            return Err(WriteError::FrameCount {
                got: frames.len(),
                expected: self.views.len(),
            });
        }
        for (f, (v, buf)) in frames.iter().zip(self.meta.views.iter().zip(&self.views)) {
            let hw = v.width * v.height;
            let p = buf.class.len();
            for (field, got, expected) in [
                ("rgb", f.rgb.len(), hw * 3),
                ("seg", f.seg.len(), hw),
                ("points", f.points.len(), 2 * p),
                ("visible", f.visible.len(), p),
            ] {
                if got != expected {
                    return Err(WriteError::FrameSize {
                        view: v.name.clone(),
                        field,
                        got,
                        expected,
                    });
                }
            }
        }
        let d = self.meta.proprio_names.len();
        if proprio.len() != d {
            return Err(WriteError::StepSize {
                field: "proprio",
                got: proprio.len(),
                expected: d,
            });
        }
        let a = self.meta.action_space.as_ref().map(|s| s.names.len());
        match (a, action) {
            (Some(a), Some(act)) if act.len() == a => self.actions.extend_from_slice(act),
            (None, None) => {}
            (a, act) => {
                return Err(WriteError::StepSize {
                    field: "action",
                    got: act.map_or(0, <[f32]>::len),
                    expected: a.unwrap_or(0),
                })
            }
        }
        for (f, buf) in frames.iter().zip(self.views.iter_mut()) {
            buf.rgb.extend_from_slice(f.rgb);
            buf.seg.extend_from_slice(f.seg);
            buf.points.extend_from_slice(f.points);
            buf.visible.extend_from_slice(f.visible);
        }
        self.proprio.extend_from_slice(proprio);
        self.steps += 1;
        Ok(())
    }

    /// Writes the episode to `path` atomically (temporary file in the same folder, fsync,
    /// validation with [`Episode::open`], rename). Returns the final metadata.
    pub fn finish(mut self, path: impl AsRef<Path>) -> Result<EpisodeMeta, WriteError> {
        let path = path.as_ref();
        let _span = debug_span!("episode_write", path = %path.display()).entered();
        self.meta.num_steps = self.steps;
        let bytes = self.serialize()?;
        let tmp = temp_path(path);
        let io = |source| WriteError::Io {
            path: tmp.clone(),
            source,
        };
        let result = (|| {
            let mut file = fs::File::create(&tmp).map_err(io)?;
            file.write_all(&bytes).map_err(io)?;
            file.sync_all().map_err(io)?;
            drop(file);
            Episode::open(&tmp).map_err(|e| WriteError::Invalid(Box::new(e)))?;
            fs::rename(&tmp, path).map_err(|source| WriteError::Io {
                path: path.to_owned(),
                source,
            })
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result.map(|()| self.meta)
    }

    fn serialize(&self) -> Result<Vec<u8>, WriteError> {
        let t = self.steps;
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (v, buf) in self.meta.views.iter().zip(&self.views) {
            let (h, w, p) = (v.height, v.width, buf.class.len());
            owned.push((
                names::rgb(&v.name),
                Dtype::U8,
                vec![t, h, w, 3],
                buf.rgb.clone(),
            ));
            owned.push((
                names::seg(&v.name),
                Dtype::U8,
                vec![t, h, w],
                buf.seg.clone(),
            ));
            owned.push((
                names::track_points(&v.name),
                Dtype::F32,
                vec![t, p, 2],
                le_bytes(&buf.points),
            ));
            owned.push((
                names::track_visible(&v.name),
                Dtype::U8,
                vec![t, p],
                buf.visible.clone(),
            ));
            owned.push((
                names::track_class(&v.name),
                Dtype::U8,
                vec![p],
                buf.class.clone(),
            ));
        }
        let d = self.meta.proprio_names.len();
        owned.push((
            names::PROPRIO.into(),
            Dtype::F32,
            vec![t, d],
            le_bytes(&self.proprio),
        ));
        if let Some(space) = &self.meta.action_space {
            owned.push((
                names::ACTIONS.into(),
                Dtype::F32,
                vec![t, space.names.len()],
                le_bytes(&self.actions),
            ));
        }
        if let Some(e) = &self.task_embedding {
            owned.push((
                names::TASK_EMBEDDING.into(),
                Dtype::F32,
                vec![e.len()],
                le_bytes(e),
            ));
        }
        let mut views = Vec::with_capacity(owned.len());
        for (name, dtype, shape, data) in &owned {
            views.push((name.clone(), TensorView::new(*dtype, shape.clone(), data)?));
        }
        let mut header = HashMap::new();
        header.insert(names::META_FORMAT.to_owned(), FORMAT_NAME.to_owned());
        header.insert(names::META_VERSION.to_owned(), FORMAT_VERSION.to_string());
        header.insert(
            names::META_JSON.to_owned(),
            serde_json::to_string(&self.meta)?,
        );
        Ok(safetensors::serialize(views, Some(header))?)
    }
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// `dir/.name.tmp-<pid>`: same folder (rename stays atomic), hidden from `*.safetensors` globs.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode".to_owned());
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}
