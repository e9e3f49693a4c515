//! A model repository: several named checkpoints behind one [`Engine`], swapped without
//! dropping a session.
//!
//! `serve --models DIR` serves every checkpoint directory in `DIR` under its folder name. A
//! client names the model when its episode starts (`RequestHeader::model`, empty = the
//! default); the session's state then holds that model version until the episode ends. A
//! reload (SIGHUP) rescans `DIR` on a thread of its own, loads what is new or changed and
//! hands it to the engine, which installs it at the start of its next batch: new sessions get
//! the new version, open sessions finish on the one they started with (it is freed with the
//! last of them), nothing is dropped. All models of a repository share one serving interface
//! (views, proprio, action, chunk, tracks, sampling, history), because the serving loop plans
//! its buffers and samples query points once for all; a model that differs is refused by name.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::{Duration, SystemTime};

use tracing::{info, warn};

use crate::engine::{BatchOutput, Engine, EngineError, EngineInput, EngineSpec, EngineTimings};

/// The names a repository serves now, readable by the serving loop without touching the
/// engine (which the model thread holds while a batch runs).
#[derive(Debug, Default)]
pub struct ModelNames {
    names: RwLock<Vec<String>>,
    default: String,
}

impl ModelNames {
    /// Whether a session may start on `name` ("" = the default).
    pub fn check(&self, name: &str) -> Result<(), String> {
        let names = self.names.read().unwrap_or_else(PoisonError::into_inner);
        if name.is_empty() || names.iter().any(|n| n == name) {
            Ok(())
        } else {
            Err(format!(
                "no model {name:?}; this service has {} (default {:?})",
                names.join(", "),
                self.default
            ))
        }
    }

    fn set(&self, names: Vec<String>) {
        *self.names.write().unwrap_or_else(PoisonError::into_inner) = names;
    }
}

/// Why a repository cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum RepositoryError {
    /// The folder cannot be read.
    #[error("model repository {0}: {1}")]
    Read(PathBuf, std::io::Error),
    /// No checkpoint directory in it.
    #[error("model repository {0} holds no checkpoint directory (a folder with config.json)")]
    Empty(PathBuf),
    /// The default model is not there.
    #[error("default model {0:?} is not in the repository ({1})")]
    NoDefault(String, String),
    /// A model failed to load.
    #[error("model {0:?}: {1}")]
    Load(String, String),
    /// A model's serving interface differs from the others'.
    #[error("model {0:?} does not fit the repository's interface: {1}")]
    Interface(String, String),
}

/// One loaded version of a named model.
#[derive(Debug)]
pub struct Loaded<E> {
    name: String,
    engine: Mutex<E>,
}

/// A session's state: the model version it started on and that model's own state.
#[derive(Debug)]
pub struct RepositoryState<E: Engine> {
    model: Option<Arc<Loaded<E>>>,
    inner: E::State,
}

impl<E: Engine> Default for RepositoryState<E> {
    fn default() -> Self {
        Self {
            model: None,
            inner: E::State::default(),
        }
    }
}

impl<E: Engine> Clone for RepositoryState<E> {
    fn clone(&self) -> Self {
        Self {
            model: self.model.clone(),
            inner: self.inner.clone(),
        }
    }
}

/// Loads one checkpoint directory into an engine.
pub type Loader<E> = dyn Fn(&Path) -> Result<E, String> + Send + Sync;

/// Whether a reload was asked for since the last call (SIGHUP in the service binary).
pub type ReloadRequested = Box<dyn Fn() -> bool + Send>;

/// What identifies a checkpoint directory's contents: its files' sizes and modification times.
type Signature = Vec<(String, u64, Option<SystemTime>)>;

fn signature(dir: &Path) -> Signature {
    let mut files: Signature = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let meta = e.metadata().ok()?;
            meta.is_file().then(|| {
                (
                    e.file_name().to_string_lossy().into_owned(),
                    meta.len(),
                    meta.modified().ok(),
                )
            })
        })
        .collect();
    files.sort();
    files
}

/// The checkpoint directories of `root`, by folder name.
fn scan(root: &Path) -> Result<BTreeMap<String, PathBuf>, RepositoryError> {
    let entries = std::fs::read_dir(root).map_err(|e| RepositoryError::Read(root.into(), e))?;
    Ok(entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("config.json").is_file())
        .filter_map(|p| Some((p.file_name()?.to_str()?.to_owned(), p)))
        .collect())
}

/// The interface every model of a repository must share (the spec less its description).
fn interface(spec: &EngineSpec) -> EngineSpec {
    EngineSpec {
        description: String::new(),
        ..spec.clone()
    }
}

/// A new or changed model, from the reload thread to the engine.
struct Update<E> {
    name: String,
    model: Option<Arc<Loaded<E>>>,
}

/// Several named models behind one engine.
pub struct Repository<E: Engine> {
    spec: EngineSpec,
    current: BTreeMap<String, Arc<Loaded<E>>>,
    /// The last version of each model whose folder a reload removed: a session the loop
    /// accepted just before the reload still starts on it (a batch must not fail for it).
    removed: BTreeMap<String, Arc<Loaded<E>>>,
    default: String,
    names: Arc<ModelNames>,
    updates: Receiver<Update<E>>,
    /// Scratch of a sub-batch (one model's members), kept for its capacity.
    members: Vec<usize>,
    states: Vec<E::State>,
    out: BatchOutput,
    _watcher: std::thread::JoinHandle<()>,
}

impl<E: Engine> std::fmt::Debug for Repository<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Repository")
            .field("models", &self.current.keys().collect::<Vec<_>>())
            .field("default", &self.default)
            .finish_non_exhaustive()
    }
}

impl<E: Engine> Repository<E> {
    /// Loads every checkpoint directory of `root` with `load`; `default` (else the first name
    /// in sort order) serves sessions that name none. The reload thread asks `reload` ten
    /// times a second and rescans `root` when it says so.
    pub fn open(
        root: &Path,
        default: Option<&str>,
        load: Arc<Loader<E>>,
        reload: ReloadRequested,
    ) -> Result<Self, RepositoryError> {
        let dirs = scan(root)?;
        let default = match default {
            Some(d) => d.to_owned(),
            None => dirs
                .keys()
                .next()
                .cloned()
                .ok_or_else(|| RepositoryError::Empty(root.into()))?,
        };
        if !dirs.contains_key(&default) {
            let have = dirs.keys().cloned().collect::<Vec<_>>().join(", ");
            return Err(RepositoryError::NoDefault(default, have));
        }
        let mut current = BTreeMap::new();
        let mut signatures = BTreeMap::new();
        let mut spec: Option<EngineSpec> = None;
        for (name, dir) in &dirs {
            let engine = load(dir).map_err(|e| RepositoryError::Load(name.clone(), e))?;
            if let Some(s) = &spec {
                if interface(s) != interface(engine.spec()) {
                    return Err(RepositoryError::Interface(
                        name.clone(),
                        format!("{:?} vs {:?}", engine.spec(), s),
                    ));
                }
            } else {
                spec = Some(engine.spec().clone());
            }
            signatures.insert(name.clone(), signature(dir));
            current.insert(name.clone(), loaded(name, engine));
        }
        let mut spec = spec.ok_or_else(|| RepositoryError::Empty(root.into()))?;
        spec.description = format!(
            "repository {} (default {default})",
            dirs.keys().cloned().collect::<Vec<_>>().join(", ")
        );
        let names = Arc::new(ModelNames {
            names: RwLock::new(dirs.keys().cloned().collect()),
            default: default.clone(),
        });
        let (tx, updates) = channel();
        let watcher = Watcher {
            root: root.to_owned(),
            load,
            reload,
            signatures,
            interface: interface(&spec),
            names: names.clone(),
            updates: tx,
        };
        let watcher = std::thread::Builder::new()
            .name("samtm-reload".into())
            .spawn(move || watcher.run())
            .map_err(|e| RepositoryError::Read(root.into(), e))?;
        let out = BatchOutput::with_capacity(&spec, 1);
        Ok(Self {
            spec,
            current,
            removed: BTreeMap::new(),
            default,
            names,
            updates,
            members: Vec::new(),
            states: Vec::new(),
            out,
            _watcher: watcher,
        })
    }
}

fn loaded<E>(name: &str, engine: E) -> Arc<Loaded<E>> {
    Arc::new(Loaded {
        name: name.to_owned(),
        engine: Mutex::new(engine),
    })
}

impl<E: Engine> Repository<E> {
    /// Installs what the reload thread loaded since the last batch.
    fn install_updates(&mut self) {
        while let Ok(update) = self.updates.try_recv() {
            match update.model {
                Some(model) => {
                    info!(model = %update.name, "model installed; new sessions get it");
                    self.removed.remove(&update.name);
                    self.current.insert(update.name, model);
                }
                None => {
                    info!(model = %update.name, "model removed; its open sessions finish on it");
                    if let Some(model) = self.current.remove(&update.name) {
                        self.removed.insert(update.name, model);
                    }
                }
            }
        }
    }

    /// Gives every member without a model (its episode's first step) the model it named.
    fn resolve(
        &self,
        inputs: &[EngineInput<'_>],
        states: &mut [RepositoryState<E>],
    ) -> Result<(), EngineError> {
        for (input, state) in inputs.iter().zip(states.iter_mut()) {
            if state.model.is_some() {
                continue;
            }
            let name = match input.step.header.model_name() {
                Some("") => self.default.as_str(),
                Some(name) => name,
                None => return Err(EngineError::Input("model name is not UTF-8".into())),
            };
            let model = self
                .current
                .get(name)
                .or_else(|| self.removed.get(name))
                .ok_or_else(|| EngineError::Input(format!("no model {name:?}")))?;
            state.model = Some(model.clone());
        }
        Ok(())
    }

    /// Runs `f` on each model's members of the batch in turn (one sub-batch per version),
    /// the members' own states lent to it.
    fn per_model(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [RepositoryState<E>],
        mut f: impl FnMut(
            &mut E,
            &[EngineInput<'_>],
            &mut [E::State],
            &mut BatchOutput,
        ) -> Result<EngineTimings, EngineError>,
        mut place: impl FnMut(&BatchOutput, usize, usize),
    ) -> Result<EngineTimings, EngineError> {
        self.install_updates();
        self.resolve(inputs, states)?;
        let mut done = vec![false; inputs.len()];
        let mut total = EngineTimings::default();
        let mut sub_inputs = Vec::with_capacity(inputs.len());
        for first in 0..inputs.len() {
            if done[first] {
                continue;
            }
            let Some(model) = states[first].model.clone() else {
                continue;
            };
            self.members.clear();
            self.members.extend((first..inputs.len()).filter(|&i| {
                !done[i]
                    && states[i]
                        .model
                        .as_ref()
                        .is_some_and(|m| Arc::ptr_eq(m, &model))
            }));
            sub_inputs.clear();
            self.states.clear();
            for &i in &self.members {
                done[i] = true;
                sub_inputs.push(inputs[i]);
                self.states.push(std::mem::take(&mut states[i].inner));
            }
            let n = self.members.len();
            if self.out.chunks.len() < n * self.spec.chunk * self.spec.action_dim {
                self.out = BatchOutput::with_capacity(&self.spec, n);
            }
            let result = {
                let mut engine = model.engine.lock().unwrap_or_else(PoisonError::into_inner);
                f(&mut engine, &sub_inputs, &mut self.states, &mut self.out)
            };
            for (&i, state) in self.members.iter().zip(self.states.drain(..)) {
                states[i].inner = state;
            }
            let t = result.map_err(|e| match e {
                EngineError::Input(m) => EngineError::Input(format!("{}: {m}", model.name)),
                EngineError::Model(m) => EngineError::Model(format!("{}: {m}", model.name)),
            })?;
            for (b, &i) in self.members.iter().enumerate() {
                place(&self.out, b, i);
            }
            total.preprocess_us += t.preprocess_us;
            total.planner_us += t.planner_us;
            total.policy_us += t.policy_us;
        }
        Ok(total)
    }
}

impl<E: Engine> Engine for Repository<E> {
    type State = RepositoryState<E>;

    fn spec(&self) -> &EngineSpec {
        &self.spec
    }

    fn models(&self) -> Option<Arc<ModelNames>> {
        Some(self.names.clone())
    }

    fn run(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [Self::State],
        out: &mut BatchOutput,
    ) -> Result<EngineTimings, EngineError> {
        let per_chunk = self.spec.chunk * self.spec.action_dim;
        let per_tracks =
            self.spec.views.len() * self.spec.points_per_view * self.spec.track_len * 2;
        self.per_model(
            inputs,
            states,
            |engine, inputs, states, sub| engine.run(inputs, states, sub),
            |sub, b, i| {
                let (from, to) = (b * per_chunk, i * per_chunk);
                if let (Some(src), Some(dst)) = (
                    sub.chunks.get(from..from + per_chunk),
                    out.chunks.get_mut(to..to + per_chunk),
                ) {
                    dst.copy_from_slice(src);
                }
                let (from, to) = (b * per_tracks, i * per_tracks);
                if let (Some(src), Some(dst)) = (
                    sub.tracks.get(from..from + per_tracks),
                    out.tracks.get_mut(to..to + per_tracks),
                ) {
                    dst.copy_from_slice(src);
                }
            },
        )
    }

    fn observe(
        &mut self,
        inputs: &[EngineInput<'_>],
        states: &mut [Self::State],
    ) -> Result<EngineTimings, EngineError> {
        self.per_model(
            inputs,
            states,
            |engine, inputs, states, _| engine.observe(inputs, states),
            |_, _, _| {},
        )
    }
}

/// The reload thread's side.
struct Watcher<E> {
    root: PathBuf,
    load: Arc<Loader<E>>,
    reload: ReloadRequested,
    signatures: BTreeMap<String, Signature>,
    interface: EngineSpec,
    names: Arc<ModelNames>,
    updates: Sender<Update<E>>,
}

impl<E: Engine> Watcher<E> {
    fn run(mut self) {
        loop {
            std::thread::sleep(Duration::from_millis(100));
            if !(self.reload)() {
                continue;
            }
            if self.rescan().is_err() {
                return; // the engine is gone: the service stopped
            }
        }
    }

    /// Loads what is new or changed, forgets what is gone; Err when the engine is gone.
    fn rescan(&mut self) -> Result<(), ()> {
        let dirs = match scan(&self.root) {
            Ok(d) => d,
            Err(e) => {
                warn!(error = %e, "reload: cannot read the repository; nothing changed");
                return Ok(());
            }
        };
        let mut served: Vec<String> = Vec::new();
        for (name, dir) in &dirs {
            let sig = signature(dir);
            if self.signatures.get(name) == Some(&sig) {
                served.push(name.clone());
                continue;
            }
            match (self.load)(dir) {
                Ok(engine) if interface(engine.spec()) == self.interface => {
                    self.updates
                        .send(Update {
                            name: name.clone(),
                            model: Some(loaded(name, engine)),
                        })
                        .map_err(|_| ())?;
                    self.signatures.insert(name.clone(), sig);
                    served.push(name.clone());
                }
                Ok(_) => {
                    warn!(model = %name, "reload: refused, its interface differs from the repository's")
                }
                Err(e) => warn!(model = %name, error = %e, "reload: refused, it does not load"),
            }
            // A refused new version leaves the old one served (if any).
            if !served.contains(name) && self.signatures.contains_key(name) {
                served.push(name.clone());
            }
        }
        let gone: Vec<String> = self
            .signatures
            .keys()
            .filter(|n| !dirs.contains_key(*n))
            .cloned()
            .collect();
        for name in gone {
            if name == self.names.default {
                warn!(model = %name, "reload: the default model's folder is gone; it stays served");
                served.push(name);
                continue;
            }
            self.signatures.remove(&name);
            self.updates
                .send(Update { name, model: None })
                .map_err(|_| ())?;
        }
        served.sort();
        info!(models = %served.join(", "), "reload done");
        self.names.set(served);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::NoopEngine;

    /// A repository folder with checkpoint folders `names` (an empty config.json each) and a
    /// loader that gives folder `odd` another proprio size.
    fn open(names: &[&str], odd: &str) -> Result<Repository<NoopEngine>, RepositoryError> {
        let root = tempfile::tempdir().unwrap();
        for n in names {
            std::fs::create_dir(root.path().join(n)).unwrap();
            std::fs::write(root.path().join(n).join("config.json"), "{}").unwrap();
        }
        std::fs::create_dir(root.path().join("not-a-checkpoint")).unwrap();
        let odd = odd.to_owned();
        let load: Arc<Loader<NoopEngine>> = Arc::new(move |dir: &Path| {
            let mut spec = NoopEngine::default_spec();
            if dir.ends_with(&odd) {
                spec.proprio_dim += 1;
            }
            Ok(NoopEngine::new(spec))
        });
        Repository::open(root.path(), None, load, Box::new(|| false))
    }

    #[test]
    fn names_come_from_the_folders_and_unknown_ones_are_refused() {
        let repo = open(&["b", "a"], "none").unwrap();
        let names = repo.models().unwrap();
        assert!(names.check("a").is_ok() && names.check("b").is_ok() && names.check("").is_ok());
        let e = names.check("c").unwrap_err();
        assert!(e.contains("a, b") && e.contains("default \"a\""), "{e}");
        assert!(repo.spec().description.contains("a, b (default a)"));
    }

    #[test]
    fn a_model_with_another_interface_is_refused_by_name() {
        match open(&["a", "b"], "b") {
            Err(RepositoryError::Interface(name, _)) => assert_eq!(name, "b"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(open(&[], "none"), Err(RepositoryError::Empty(_))));
    }
}
