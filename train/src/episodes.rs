//! The episodes of a training run: every `*.safetensors` in a folder, opened (mmaped and
//! validated by samtm-dataset) in file-name order, with the views checked to agree.

use std::path::{Path, PathBuf};

use samtm_dataset::{Episode, ViewMeta};

use crate::error::TrainError;

/// Episodes sharing one view layout.
#[derive(Debug)]
pub struct EpisodeSet {
    pub episodes: Vec<Episode>,
    pub views: Vec<ViewMeta>,
}

impl EpisodeSet {
    /// Opens every episode file in `dir` (sorted by name); `limit` keeps only the first ones.
    pub fn open_dir(dir: &Path, limit: Option<usize>) -> Result<Self, TrainError> {
        let mut files = list_episode_files(dir)?;
        if let Some(n) = limit {
            files.truncate(n);
        }
        Self::open_files(&files)
    }

    /// Opens the given files; they must have the same views (names, roles, sizes).
    pub fn open_files(files: &[PathBuf]) -> Result<Self, TrainError> {
        let _span = tracing::info_span!("open_episodes", n = files.len()).entered();
        if files.is_empty() {
            return Err(TrainError::Config("no episode files given".into()));
        }
        let mut episodes = Vec::with_capacity(files.len());
        for f in files {
            episodes.push(Episode::open(f)?);
        }
        let views = episodes[0].meta().views.clone();
        for ep in &episodes[1..] {
            if ep.meta().views != views {
                return Err(TrainError::Config(format!(
                    "{}: views {:?} differ from {}'s {:?}",
                    ep.path().display(),
                    ep.meta().views,
                    episodes[0].path().display(),
                    views
                )));
            }
        }
        Ok(Self { episodes, views })
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Total steps over the given episodes.
    pub fn steps(&self, which: &[usize]) -> usize {
        which.iter().map(|&i| self.episodes[i].num_steps()).sum()
    }
}

/// `*.safetensors` files directly inside `dir`, sorted by name.
pub fn list_episode_files(dir: &Path) -> Result<Vec<PathBuf>, TrainError> {
    let io = |source| TrainError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // Skip the writers' temporaries (".name.tmp-<pid>") and anything hidden.
        if name.starts_with('.') || !name.ends_with(".safetensors") {
            continue;
        }
        files.push(path);
    }
    files.sort();
    if files.is_empty() {
        return Err(TrainError::Config(format!(
            "{}: no *.safetensors episode files",
            dir.display()
        )));
    }
    Ok(files)
}
