//! Checks run by `Episode::open`: metadata, tensor dtypes and shapes, tensor contents.

use std::collections::{HashMap, HashSet};
use std::ops::Range;

use safetensors::tensor::{Dtype, Metadata, TensorInfo};

use crate::error::{EpisodeErrorKind as K, MetaProblem};
use crate::meta::{EpisodeMeta, FORMAT_NAME, FORMAT_VERSION};
use crate::names;

/// Reads `format`, `version` and `meta` from `__metadata__`.
pub(crate) fn parse_header_meta(md: &Metadata) -> Result<EpisodeMeta, K> {
    let empty = HashMap::new();
    let kv = md.metadata().as_ref().unwrap_or(&empty);
    let get = |key: &'static str| kv.get(key).ok_or(K::MissingMetadata { key });
    let format = get(names::META_FORMAT)?;
    if format != FORMAT_NAME {
        return Err(K::Format {
            got: format.clone(),
        });
    }
    let version = get(names::META_VERSION)?;
    if version.trim().parse::<u32>().ok() != Some(FORMAT_VERSION) {
        return Err(K::Version {
            got: version.clone(),
            supported: FORMAT_VERSION,
        });
    }
    Ok(serde_json::from_str(get(names::META_JSON)?)?)
}

fn meta_err(field: &'static str, problem: MetaProblem) -> K {
    K::Meta { field, problem }
}

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Checks the metadata on its own (tensors are checked against it afterwards).
pub(crate) fn check_meta(meta: &EpisodeMeta) -> Result<(), K> {
    if meta.views.is_empty() {
        return Err(meta_err("views", MetaProblem::Empty));
    }
    let mut seen = HashSet::new();
    for v in &meta.views {
        if !valid_name(&v.name) {
            return Err(meta_err(
                "views[].name",
                MetaProblem::BadName {
                    value: v.name.clone(),
                },
            ));
        }
        if !seen.insert(v.name.as_str()) {
            return Err(meta_err(
                "views[].name",
                MetaProblem::Duplicate {
                    value: v.name.clone(),
                },
            ));
        }
        if v.width == 0 || v.height == 0 {
            return Err(meta_err("views[].width/height", MetaProblem::NotPositive));
        }
    }
    let mut labels = HashSet::new();
    for c in &meta.classes {
        if c.label == 0 {
            return Err(meta_err("classes[].label", MetaProblem::BackgroundLabel));
        }
        if !labels.insert(c.label) {
            return Err(meta_err(
                "classes[].label",
                MetaProblem::Duplicate {
                    value: c.label.to_string(),
                },
            ));
        }
    }
    if meta.num_steps == 0 {
        return Err(meta_err("num_steps", MetaProblem::NotPositive));
    }
    if !(meta.control_hz.is_finite() && meta.control_hz > 0.0) {
        return Err(meta_err("control_hz", MetaProblem::NotPositive));
    }
    if let Some(space) = &meta.action_space {
        let a = space.names.len();
        for (field, len) in [
            ("action_space.low", space.low.len()),
            ("action_space.high", space.high.len()),
        ] {
            if len != a {
                return Err(meta_err(
                    field,
                    MetaProblem::Mismatch {
                        got: len,
                        expected: a,
                    },
                ));
            }
        }
    }
    Ok(())
}

/// Looks tensors up by name, checking dtype and exact shape; records which were used.
pub(crate) struct Tensors<'m> {
    infos: HashMap<String, &'m TensorInfo>,
    used: HashSet<String>,
    data_start: usize,
}

impl<'m> Tensors<'m> {
    pub(crate) fn new(md: &'m Metadata, header_len: usize) -> Self {
        Self {
            infos: md.tensors(),
            used: HashSet::new(),
            data_start: 8 + header_len,
        }
    }

    pub(crate) fn contains(&self, name: &str) -> bool {
        self.infos.contains_key(name)
    }

    /// The file byte range of tensor `name`, which must have `dtype` and `shape`.
    pub(crate) fn get(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<Range<usize>, K> {
        let info = self.infos.get(name).ok_or_else(|| K::MissingTensor {
            name: name.to_owned(),
        })?;
        if info.dtype != dtype {
            return Err(K::Dtype {
                name: name.to_owned(),
                expected: dtype_name(dtype),
                got: format!("{:?}", info.dtype),
            });
        }
        if info.shape != shape {
            return Err(K::Shape {
                name: name.to_owned(),
                expected: format!("{shape:?}"),
                got: info.shape.clone(),
            });
        }
        self.used.insert(name.to_owned());
        let (a, b) = info.data_offsets;
        Ok(self.data_start + a..self.data_start + b)
    }

    /// The shape of `name`, for tensors whose trailing size the metadata does not fix.
    pub(crate) fn shape(&self, name: &str) -> Result<&[usize], K> {
        self.infos
            .get(name)
            .map(|i| i.shape.as_slice())
            .ok_or_else(|| K::MissingTensor {
                name: name.to_owned(),
            })
    }

    /// Fails on the first tensor that no `get` asked for.
    pub(crate) fn no_extras(&self) -> Result<(), K> {
        let mut extra: Vec<&String> = self
            .infos
            .keys()
            .filter(|k| !self.used.contains(*k))
            .collect();
        extra.sort();
        match extra.first() {
            Some(name) => Err(K::UnexpectedTensor {
                name: (*name).clone(),
            }),
            None => Ok(()),
        }
    }
}

fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::U8 => "U8",
        Dtype::F32 => "F32",
        _ => "another dtype",
    }
}

/// Every value is 0 or a label of the class table (`allow_background`: 0 allowed).
pub(crate) fn check_labels(
    name: &str,
    data: &[u8],
    table: &[bool; 256],
    allow_background: bool,
) -> Result<(), K> {
    for (index, &label) in data.iter().enumerate() {
        let ok = if label == 0 {
            allow_background
        } else {
            table[usize::from(label)]
        };
        if !ok {
            return Err(K::LabelOutsideTable {
                name: name.to_owned(),
                index,
                label,
            });
        }
    }
    Ok(())
}

pub(crate) fn check_binary(name: &str, data: &[u8]) -> Result<(), K> {
    match data.iter().position(|&v| v > 1) {
        Some(index) => Err(K::NotBinary {
            name: name.to_owned(),
            index,
            value: data[index],
        }),
        None => Ok(()),
    }
}

pub(crate) fn check_finite(name: &str, data: &[f32]) -> Result<(), K> {
    match data.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(K::NonFinite {
            name: name.to_owned(),
            index,
        }),
        None => Ok(()),
    }
}
