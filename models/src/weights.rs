//! Where the weights come from: a checked, mmaped safetensors file (inference), or a seeded
//! initialiser (fresh checkpoints). Both are `VarBuilder` backends that record every tensor
//! they hand out, so the same model code serves loading, initialising and saving.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{ModelError, Result};

/// Tensors handed out by a backend, by full key.
pub type TensorMap = BTreeMap<String, Tensor>;

#[derive(Debug, Default)]
struct Record {
    used: HashMap<String, Tensor>,
    failure: Option<ModelError>,
}

fn lock(r: &Mutex<Record>) -> std::sync::MutexGuard<'_, Record> {
    r.lock().unwrap_or_else(PoisonError::into_inner)
}

struct CheckedFile {
    path: PathBuf,
    st: MmapedSafetensors,
    record: Arc<Mutex<Record>>,
}

impl CheckedFile {
    fn fail(&self, e: ModelError) -> candle_core::Error {
        let msg = e.to_string();
        let mut r = lock(&self.record);
        if r.failure.is_none() {
            r.failure = Some(e);
        }
        candle_core::Error::Msg(msg)
    }
}

impl SimpleBackend for CheckedFile {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let view = match self.st.get(name) {
            Ok(v) => v,
            Err(_) => {
                return Err(self.fail(ModelError::MissingTensor {
                    path: self.path.clone(),
                    key: name.to_string(),
                    expected: s.dims().to_vec(),
                }))
            }
        };
        if view.shape() != s.dims() {
            return Err(self.fail(ModelError::ShapeMismatch {
                path: self.path.clone(),
                key: name.to_string(),
                expected: s.dims().to_vec(),
                found: view.shape().to_vec(),
            }));
        }
        use safetensors::Dtype as S;
        if !matches!(view.dtype(), S::F32 | S::F16 | S::BF16 | S::F64) {
            return Err(self.fail(ModelError::UnsupportedDtype {
                path: self.path.clone(),
                key: name.to_string(),
                dtype: format!("{:?}", view.dtype()),
            }));
        }
        let t = self.st.load(name, dev)?.to_dtype(dtype)?;
        lock(&self.record).used.insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.st.load(name, dev)?.to_dtype(dtype)?;
        lock(&self.record).used.insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.st.get(name).is_ok()
    }
}

/// A safetensors weight file opened for building one or more networks from it.
pub struct WeightFile {
    path: PathBuf,
    keys: Vec<String>,
    record: Arc<Mutex<Record>>,
    vb: VarBuilder<'static>,
}

impl std::fmt::Debug for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightFile")
            .field("path", &self.path)
            .finish()
    }
}

impl std::fmt::Debug for SeededWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeededWeights").finish_non_exhaustive()
    }
}

impl std::fmt::Debug for CheckedFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CheckedFile")
            .field("path", &self.path)
            .finish()
    }
}

impl WeightFile {
    /// Memory-maps `path`. Every `get` through [`WeightFile::vb`] is checked against the file's
    /// header (key present, shape equal, float dtype) and converted to f32.
    pub fn open(path: &Path, device: &Device) -> Result<Self> {
        if let Err(source) = std::fs::metadata(path) {
            return Err(ModelError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
        #[allow(unsafe_code)]
        // SAFETY: the mapping is only read. samtm never modifies a weight file in place (saves
        // write a new file and rename it over the old one), so the mapped bytes stay valid.
        let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| ModelError::WeightFile {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let keys = st.tensors().into_iter().map(|(k, _)| k).collect();
        let record = Arc::new(Mutex::new(Record::default()));
        let backend = CheckedFile {
            path: path.to_path_buf(),
            st,
            record: record.clone(),
        };
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        Ok(Self {
            path: path.to_path_buf(),
            keys,
            record,
            vb,
        })
    }

    /// The builder to pass to `TrackPlanner::new` / `TrackPolicy::new`.
    pub fn vb(&self) -> VarBuilder<'static> {
        self.vb.clone()
    }

    /// Runs a network constructor; on failure returns the precise load error (missing key,
    /// shape mismatch) recorded by the backend rather than candle's generic one.
    pub fn build<T>(&self, f: impl FnOnce(VarBuilder<'static>) -> Result<T>) -> Result<T> {
        match f(self.vb()) {
            Ok(t) => Ok(t),
            Err(e) => Err(lock(&self.record).failure.take().unwrap_or(e)),
        }
    }

    /// Ends loading: fails if the file holds keys that were not used and that `ignorable`
    /// does not accept; returns the used tensors.
    pub fn finish(self, ignorable: impl Fn(&str) -> bool) -> Result<TensorMap> {
        let record = lock(&self.record);
        let mut unused: Vec<&String> = self
            .keys
            .iter()
            .filter(|k| !record.used.contains_key(k.as_str()) && !ignorable(k))
            .collect();
        unused.sort();
        if let Some(first) = unused.first() {
            return Err(ModelError::UnexpectedTensors {
                path: self.path.clone(),
                count: unused.len(),
                first: (*first).clone(),
            });
        }
        Ok(record
            .used
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect())
    }

    /// The path this file was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Keys an official ATM state_dict may hold that samtm does not use.
pub fn is_ignorable_atm_key(key: &str) -> bool {
    key.ends_with("num_batches_tracked")
        || key.ends_with("temporal_position_encoding_fn.inv_freq")
        || key.starts_with("extra_encoder.proprio_mlp.")
        || key.starts_with("language_encoder_spatial.")
        || key.starts_with("language_encoder_temporal.")
}

/// Seeded initialiser: each tensor's values depend only on (seed, key), never on the order of
/// construction, so a preset + seed always gives the same checkpoint.
struct SeededInit {
    seed: u64,
    record: Arc<Mutex<Record>>,
}

impl std::fmt::Debug for SeededInit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeededInit")
            .field("seed", &self.seed)
            .finish()
    }
}

fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn init_values(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let fan_in: usize = shape.dims().iter().skip(1).product::<usize>().max(1);
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> f32 {
        // Box-Muller.
        let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        let u2: f64 = rng.random::<f64>();
        (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Randn { mean, stdev } => (0..n).map(|_| normal(rng, mean, stdev)).collect(),
        Init::Uniform { lo, up } => (0..n)
            .map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32)
            .collect(),
        Init::Kaiming { .. } => {
            let std = (2.0 / fan_in as f64).sqrt();
            (0..n).map(|_| normal(rng, 0.0, std)).collect()
        }
    }
}

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(t) = lock(&self.record).used.get(name) {
            return Ok(t.clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ fnv1a(name));
        let values = init_values(h, &s, &mut rng);
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        lock(&self.record).used.insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        lock(&self.record).used.get(name).cloned().ok_or_else(|| {
            candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            }
        })
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        // Nothing pre-exists: fixed buffers are computed by the model.
        false
    }
}

/// A seeded initialiser as a `VarBuilder`, plus access to what it created.
pub struct SeededWeights {
    record: Arc<Mutex<Record>>,
    vb: VarBuilder<'static>,
}

impl SeededWeights {
    /// A fresh initialiser on `device`.
    pub fn new(seed: u64, device: &Device) -> Self {
        let record = Arc::new(Mutex::new(Record::default()));
        let backend = SeededInit {
            seed,
            record: record.clone(),
        };
        let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
        Self { record, vb }
    }

    /// The builder to pass to the constructors.
    pub fn vb(&self) -> VarBuilder<'static> {
        self.vb.clone()
    }

    /// Every tensor created so far.
    pub fn tensors(&self) -> TensorMap {
        lock(&self.record)
            .used
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }
}

/// Writes `tensors` to `path` atomically (a temporary file in the same directory, then rename).
pub fn save_safetensors(tensors: &TensorMap, path: &Path) -> Result<()> {
    let tmp = tmp_path(path);
    let map: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F32)?.contiguous()?)))
        .collect::<Result<_>>()?;
    candle_core::safetensors::save(&map, &tmp)?;
    std::fs::rename(&tmp, path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// `<dir>/.<name>.tmp-<pid>` next to `path`.
pub(crate) fn tmp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Keys of `map` that start with `prefix.`, with the prefix removed.
pub fn strip_prefix(map: &TensorMap, prefix: &str) -> TensorMap {
    let p = format!("{prefix}.");
    map.iter()
        .filter_map(|(k, v)| k.strip_prefix(&p).map(|s| (s.to_string(), v.clone())))
        .collect()
}
