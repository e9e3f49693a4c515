//! `Episode`: an opened, validated, memory-mapped episode file.

use std::ops::Range;
use std::path::{Path, PathBuf};

use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use samtm_sampler::LabelMap;
use tracing::debug_span;

use crate::error::{EpisodeError, EpisodeErrorKind as K, MetaProblem};
use crate::meta::{EpisodeMeta, ViewMeta};
use crate::names;
use crate::storage::{Bytes, F32Data};
use crate::validate::{
    check_binary, check_finite, check_labels, check_meta, parse_header_meta, Tensors,
};

#[derive(Debug)]
struct ViewSlots {
    rgb: Range<usize>,
    seg: Range<usize>,
    points: F32Data,
    visible: Range<usize>,
    class: Range<usize>,
    num_points: usize,
}

/// An episode file, validated on open; accessors are zero-copy slices of the mapping.
#[derive(Debug)]
pub struct Episode {
    path: PathBuf,
    bytes: Bytes,
    meta: EpisodeMeta,
    views: Vec<ViewSlots>,
    proprio: F32Data,
    proprio_dim: usize,
    actions: Option<(F32Data, usize)>,
    task_embedding: Option<F32Data>,
}

impl Episode {
    /// Maps and validates `path`: header, metadata, every tensor's dtype and shape, labels in
    /// the class table, visibility flags 0/1, finite floats, no unknown tensors.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, EpisodeError> {
        let path = path.as_ref();
        let _span = debug_span!("episode_open", path = %path.display()).entered();
        let wrap = |kind: K| EpisodeError {
            path: path.to_owned(),
            kind,
        };
        let bytes = Bytes::map(path).map_err(|e| wrap(K::Io(e)))?;
        Self::from_bytes(path, bytes).map_err(wrap)
    }

    fn from_bytes(path: &Path, bytes: Bytes) -> Result<Self, K> {
        let all = bytes.all();
        let (header_len, md) = SafeTensors::read_metadata(all)?;
        let meta = parse_header_meta(&md)?;
        check_meta(&meta)?;
        let mut tensors = Tensors::new(&md, header_len);
        let t = meta.num_steps;

        let mut table = [false; 256];
        for c in &meta.classes {
            table[usize::from(c.label)] = true;
        }

        let mut views = Vec::with_capacity(meta.views.len());
        for v in &meta.views {
            let (h, w) = (v.height, v.width);
            let rgb = tensors.get(&names::rgb(&v.name), Dtype::U8, &[t, h, w, 3])?;
            let seg_name = names::seg(&v.name);
            let seg = tensors.get(&seg_name, Dtype::U8, &[t, h, w])?;
            check_labels(&seg_name, &all[seg.clone()], &table, true)?;

            let class_name = names::track_class(&v.name);
            let p = match tensors.shape(&class_name)? {
                [p] => *p,
                other => {
                    return Err(K::Shape {
                        name: class_name,
                        expected: "[P]".to_owned(),
                        got: other.to_vec(),
                    })
                }
            };
            let class = tensors.get(&class_name, Dtype::U8, &[p])?;
            // Tracked background points (class 0) are allowed: a moving camera's background.
            check_labels(&class_name, &all[class.clone()], &table, true)?;
            let points_name = names::track_points(&v.name);
            let points = F32Data::new(all, tensors.get(&points_name, Dtype::F32, &[t, p, 2])?);
            check_finite(&points_name, points.get(all))?;
            let vis_name = names::track_visible(&v.name);
            let visible = tensors.get(&vis_name, Dtype::U8, &[t, p])?;
            check_binary(&vis_name, &all[visible.clone()])?;
            views.push(ViewSlots {
                rgb,
                seg,
                points,
                visible,
                class,
                num_points: p,
            });
        }

        let d = meta.proprio_names.len();
        let proprio = F32Data::new(all, tensors.get(names::PROPRIO, Dtype::F32, &[t, d])?);
        check_finite(names::PROPRIO, proprio.get(all))?;

        let actions = match (&meta.action_space, tensors.contains(names::ACTIONS)) {
            (Some(space), true) => {
                let a = space.names.len();
                let data = F32Data::new(all, tensors.get(names::ACTIONS, Dtype::F32, &[t, a])?);
                check_finite(names::ACTIONS, data.get(all))?;
                Some((data, a))
            }
            (None, false) => None,
            (Some(_), false) => {
                return Err(K::Meta {
                    field: "action_space",
                    problem: MetaProblem::SpaceWithoutActions,
                })
            }
            (None, true) => {
                return Err(K::Meta {
                    field: "action_space",
                    problem: MetaProblem::ActionsWithoutSpace,
                })
            }
        };

        let task_embedding = if tensors.contains(names::TASK_EMBEDDING) {
            let e = match tensors.shape(names::TASK_EMBEDDING)? {
                [e] => *e,
                other => {
                    return Err(K::Shape {
                        name: names::TASK_EMBEDDING.to_owned(),
                        expected: "[E]".to_owned(),
                        got: other.to_vec(),
                    })
                }
            };
            let data = F32Data::new(all, tensors.get(names::TASK_EMBEDDING, Dtype::F32, &[e])?);
            check_finite(names::TASK_EMBEDDING, data.get(all))?;
            Some(data)
        } else {
            None
        };
        tensors.no_extras()?;
        drop(tensors);
        drop(md);

        Ok(Self {
            path: path.to_owned(),
            bytes,
            meta,
            views,
            proprio,
            proprio_dim: d,
            actions,
            task_embedding,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// T.
    pub fn num_steps(&self) -> usize {
        self.meta.num_steps
    }

    /// Number of views.
    pub fn num_views(&self) -> usize {
        self.views.len()
    }

    /// View `i` (order of `meta.views`).
    pub fn view(&self, i: usize) -> Option<ViewData<'_>> {
        let slots = self.views.get(i)?;
        let meta = self.meta.views.get(i)?;
        let all = self.bytes.all();
        Some(ViewData {
            meta,
            steps: self.meta.num_steps,
            rgb: &all[slots.rgb.clone()],
            seg: &all[slots.seg.clone()],
            points: slots.points.get(all),
            visible: &all[slots.visible.clone()],
            class: &all[slots.class.clone()],
            num_points: slots.num_points,
        })
    }

    /// The view with this name.
    pub fn view_by_name(&self, name: &str) -> Option<ViewData<'_>> {
        self.view(self.meta.view_index(name)?)
    }

    /// All views in order.
    pub fn views(&self) -> impl Iterator<Item = ViewData<'_>> {
        (0..self.views.len()).filter_map(|i| self.view(i))
    }

    /// D, the proprio size.
    pub fn proprio_dim(&self) -> usize {
        self.proprio_dim
    }

    /// All proprio, (T, D) row-major.
    pub fn proprio_all(&self) -> &[f32] {
        self.proprio.get(self.bytes.all())
    }

    /// Proprio at step `t` (D values).
    pub fn proprio(&self, t: usize) -> Option<&[f32]> {
        row(self.proprio_all(), self.proprio_dim, t)
    }

    /// Whether the episode has actions.
    pub fn has_actions(&self) -> bool {
        self.actions.is_some()
    }

    /// A, the action size (None for action-free episodes).
    pub fn action_dim(&self) -> Option<usize> {
        self.actions.as_ref().map(|(_, a)| *a)
    }

    /// All actions, (T, A) row-major.
    pub fn actions_all(&self) -> Option<&[f32]> {
        self.actions.as_ref().map(|(d, _)| d.get(self.bytes.all()))
    }

    /// The action taken at step `t`, after observing step `t` (A values).
    pub fn action(&self, t: usize) -> Option<&[f32]> {
        let (data, a) = self.actions.as_ref()?;
        row(data.get(self.bytes.all()), *a, t)
    }

    /// The task embedding, if stored.
    pub fn task_embedding(&self) -> Option<&[f32]> {
        self.task_embedding
            .as_ref()
            .map(|d| d.get(self.bytes.all()))
    }
}

fn row<T>(data: &[T], width: usize, t: usize) -> Option<&[T]> {
    data.get(t.checked_mul(width)?..(t + 1).checked_mul(width)?)
}

/// One view of an episode: zero-copy slices.
#[derive(Debug, Clone, Copy)]
pub struct ViewData<'a> {
    meta: &'a ViewMeta,
    steps: usize,
    rgb: &'a [u8],
    seg: &'a [u8],
    points: &'a [f32],
    visible: &'a [u8],
    class: &'a [u8],
    num_points: usize,
}

impl<'a> ViewData<'a> {
    /// Name, role, size.
    pub fn meta(&self) -> &'a ViewMeta {
        self.meta
    }

    /// W.
    pub fn width(&self) -> usize {
        self.meta.width
    }

    /// H.
    pub fn height(&self) -> usize {
        self.meta.height
    }

    /// T.
    pub fn num_steps(&self) -> usize {
        self.steps
    }

    /// P, the number of tracked points.
    pub fn num_points(&self) -> usize {
        self.num_points
    }

    /// RGB at step `t`: (H, W, 3) row-major.
    pub fn rgb(&self, t: usize) -> Option<&'a [u8]> {
        row(self.rgb, self.meta.height * self.meta.width * 3, t)
    }

    /// All RGB: (T, H, W, 3).
    pub fn rgb_all(&self) -> &'a [u8] {
        self.rgb
    }

    /// Class labels at step `t`: (H, W) row-major, 0 = background.
    pub fn seg(&self, t: usize) -> Option<&'a [u8]> {
        row(self.seg, self.meta.height * self.meta.width, t)
    }

    /// Class labels at step `t` as a sampler label map.
    pub fn label_map(&self, t: usize) -> Option<LabelMap<'a>> {
        LabelMap::new(self.seg(t)?, self.meta.width, self.meta.height).ok()
    }

    /// Track points at step `t`: (P, 2) interleaved normalised (x / W, y / H).
    pub fn points(&self, t: usize) -> Option<&'a [f32]> {
        row(self.points, 2 * self.num_points, t)
    }

    /// All track points: (T, P, 2).
    pub fn points_all(&self) -> &'a [f32] {
        self.points
    }

    /// Visibility at step `t` (P flags, 0/1).
    pub fn visible(&self, t: usize) -> Option<&'a [u8]> {
        row(self.visible, self.num_points, t)
    }

    /// All visibility: (T, P).
    pub fn visible_all(&self) -> &'a [u8] {
        self.visible
    }

    /// Class label of each tracked point (P).
    pub fn classes(&self) -> &'a [u8] {
        self.class
    }
}
