//! Trainable networks: seeded initial weights copied into a `VarMap`, so the same seed gives
//! the same starting point (candle's CPU generator cannot be seeded).

use candle_core::{DType, Device, Var};
use candle_nn::{VarBuilder, VarMap};
use samtm_models::{ModelError, SeededWeights};

use crate::error::TrainError;

/// Builds a network with `build` twice: once from a seeded initialiser (to draw the weights),
/// once from a `VarMap` holding copies of them as variables. Returns the map and the network.
pub fn seeded_varmap<T>(
    seed: u64,
    device: &Device,
    build: impl Fn(VarBuilder<'static>) -> Result<T, ModelError>,
) -> Result<(VarMap, T), TrainError> {
    let init = SeededWeights::new(seed, device);
    build(init.vb())?;
    let varmap = VarMap::new();
    {
        let mut data = varmap
            .data()
            .lock()
            .map_err(|_| TrainError::Config("VarMap lock poisoned".into()))?;
        for (name, t) in init.tensors() {
            data.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let model = build(vb)?;
    Ok((varmap, model))
}

/// The variables the optimiser updates: everything except BatchNorm running statistics.
pub fn trainable_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>, TrainError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| TrainError::Config("VarMap lock poisoned".into()))?;
    Ok(data
        .iter()
        .filter(|(k, _)| !(k.ends_with("running_mean") || k.ends_with("running_var")))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}
