//! Parameter sets on disk and on the wire: safetensors save/load that checks every name and
//! shape against the model, and the expected-specs listing the server validates uploads with.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use crate::error::{Error, Result};

/// Expected tensor names → shapes of one parameter set (e.g. an encoder).
pub type TensorSpecs = BTreeMap<String, Vec<usize>>;

/// A named set of parameter tensors, as FedAvg and the server handle them.
pub type ParameterSet = BTreeMap<String, Tensor>;

/// Names and shapes of every variable in `map`.
pub fn specs_of(map: &VarMap) -> TensorSpecs {
    map.data()
        .lock()
        .map(|d| {
            d.iter()
                .map(|(k, v)| (k.clone(), v.dims().to_vec()))
                .collect()
        })
        .unwrap_or_default()
}

/// A copy of the current values of every variable in `map`.
pub fn parameters_of(map: &VarMap) -> Result<ParameterSet> {
    let data = map
        .data()
        .lock()
        .map_err(|_| Error::Input("VarMap lock poisoned".into()))?;
    data.iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
        .collect()
}

/// Checks that `tensors` holds exactly the names of `specs`, each with its shape.
pub fn check_against<'a>(
    specs: &TensorSpecs,
    tensors: impl IntoIterator<Item = (&'a String, &'a Tensor)>,
    source_name: &str,
) -> Result<()> {
    let tensors: BTreeMap<&String, &Tensor> = tensors.into_iter().collect();
    for name in tensors.keys() {
        if !specs.contains_key(*name) {
            return Err(Error::UnexpectedTensor {
                name: (*name).clone(),
                source_name: source_name.into(),
            });
        }
    }
    for (name, shape) in specs {
        let t = tensors.get(name).ok_or_else(|| Error::MissingTensor {
            name: name.clone(),
            source_name: source_name.into(),
        })?;
        if t.dims() != shape.as_slice() {
            return Err(Error::ShapeMismatch {
                name: name.clone(),
                source_name: source_name.into(),
                expected: shape.clone(),
                found: t.dims().to_vec(),
            });
        }
    }
    Ok(())
}

/// Decodes safetensors bytes and checks them against `specs` (the server's upload check).
pub fn validate_safetensors(specs: &TensorSpecs, bytes: &[u8]) -> Result<ParameterSet> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
    check_against(specs, tensors.iter(), "uploaded safetensors")?;
    Ok(tensors.into_iter().collect())
}

/// Copies `params` into the variables of `map`, after checking names and shapes.
pub fn assign(map: &VarMap, params: &ParameterSet, source_name: &str) -> Result<()> {
    check_against(&specs_of(map), params.iter(), source_name)?;
    let data = map
        .data()
        .lock()
        .map_err(|_| Error::Input("VarMap lock poisoned".into()))?;
    for (name, var) in data.iter() {
        if let Some(t) = params.get(name) {
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
    }
    Ok(())
}

/// A `VarBuilder` over a validated parameter set (e.g. an uploaded head), to build a model
/// for inference: `StyleHead::new(&cfg, var_builder_from(&params, &specs, &dev)?)`.
pub fn var_builder_from(
    params: &ParameterSet,
    specs: &TensorSpecs,
    device: &Device,
) -> Result<candle_nn::VarBuilder<'static>> {
    check_against(specs, params.iter(), "parameter set")?;
    let tensors: HashMap<String, Tensor> = params
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F32)?.to_device(device)?)))
        .collect::<Result<_>>()?;
    Ok(candle_nn::VarBuilder::from_tensors(
        tensors,
        DType::F32,
        device,
    ))
}

/// Serialises a parameter set as safetensors bytes (f32, names sorted).
pub fn to_safetensors_bytes(params: &ParameterSet) -> Result<Vec<u8>> {
    let owned: Vec<(String, Tensor)> = params
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F32)?)))
        .collect::<Result<_>>()?;
    safetensors::serialize(owned.iter().map(|(k, v)| (k.as_str(), v)), None)
        .map_err(|e| Error::Input(format!("safetensors serialisation: {e}")))
}

/// Saves every variable of `map` to `path` (safetensors).
pub fn save_varmap(map: &VarMap, path: &Path) -> Result<()> {
    save_parameters(&parameters_of(map)?, path)
}

/// Saves a parameter set to `path` (safetensors), as [`save_varmap`] saves
/// a variable map's, so [`load_varmap`] reads either.
pub fn save_parameters(params: &ParameterSet, path: &Path) -> Result<()> {
    save_tensors(
        &params.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        path,
    )
}

/// Loads `path` into `map`; the file must hold exactly `map`'s names and shapes.
pub fn load_varmap(map: &VarMap, path: &Path) -> Result<()> {
    let tensors = load_tensors(path)?;
    assign(
        map,
        &tensors.into_iter().collect(),
        &path.display().to_string(),
    )
}

/// Writes to a temporary sibling, then renames: a crash never leaves a half-written file
/// under `path`.
pub(crate) fn save_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let err = |e: String| Error::ModelFile {
        path: path.to_path_buf(),
        reason: e,
    };
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
}

pub(crate) fn load_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    if !path.exists() {
        return Err(Error::ModelFile {
            path: path.to_path_buf(),
            reason: "no such file".into(),
        });
    }
    candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| Error::ModelFile {
        path: path.to_path_buf(),
        reason: format!("not a readable safetensors file: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Init;

    fn map_with(shape: (usize, usize)) -> anyhow::Result<VarMap> {
        let map = VarMap::new();
        map.get(
            shape,
            "layer.weight",
            Init::Const(1.),
            DType::F32,
            &Device::Cpu,
        )?;
        map.get(3, "layer.bias", Init::Const(0.5), DType::F32, &Device::Cpu)?;
        Ok(map)
    }

    #[test]
    fn mismatched_files_give_typed_errors() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("m.safetensors");
        save_varmap(&map_with((3, 2))?, &path)?;
        load_varmap(&map_with((3, 2))?, &path)?;
        let Err(err) = load_varmap(&map_with((3, 4))?, &path) else {
            panic!("a shape mismatch must be an error")
        };
        assert!(
            matches!(&err, Error::ShapeMismatch { name, expected, found, .. }
                if name == "layer.weight" && expected == &[3, 4] && found == &[3, 2]),
            "{err}"
        );
        let other = VarMap::new();
        other.get(3, "layer.bias", Init::Const(0.), DType::F32, &Device::Cpu)?;
        let Err(err) = load_varmap(&other, &path) else {
            panic!("an extra tensor must be an error")
        };
        assert!(matches!(err, Error::UnexpectedTensor { ref name, .. } if name == "layer.weight"));
        let missing = dir.path().join("nope.safetensors");
        assert!(matches!(
            load_varmap(&other, &missing),
            Err(Error::ModelFile { .. })
        ));
        std::fs::write(&missing, b"garbage")?;
        assert!(matches!(
            load_varmap(&other, &missing),
            Err(Error::ModelFile { .. })
        ));
        Ok(())
    }

    #[test]
    fn bytes_round_trip_and_validate() -> anyhow::Result<()> {
        let map = map_with((3, 2))?;
        let bytes = to_safetensors_bytes(&parameters_of(&map)?)?;
        let params = validate_safetensors(&specs_of(&map), &bytes)?;
        assert_eq!(params["layer.bias"].to_vec1::<f32>()?, vec![0.5; 3]);
        let Err(err) = validate_safetensors(&specs_of(&map_with((2, 2))?), &bytes) else {
            panic!("a shape mismatch must be an error")
        };
        assert!(matches!(err, Error::ShapeMismatch { .. }));
        Ok(())
    }
}
