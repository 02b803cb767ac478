//! f32 tensors in safetensors files, read and written in one place: the learner's checkpoints
//! and analysis dumps, and the distilled chooser's network (`policy::distilled`), which actors
//! read without libtorch.

use anyhow::{anyhow, bail};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::borrow::Cow;
use std::path::Path;

/// Tensor `key` as f32 values of exactly `shape`: borrowed from the file where its bytes are
/// aligned for f32 (a checkpoint's replay buffer is large), copied where they are not.
pub fn floats<'a>(file: &SafeTensors<'a>, key: &str, shape: &[usize]) -> anyhow::Result<Cow<'a, [f32]>> {
    let view = file.tensor(key).map_err(|_| anyhow!("lacks tensor {key:?}"))?;
    if view.dtype() != Dtype::F32 || view.shape() != shape {
        bail!("tensor {key:?} is {:?} {:?}, expected F32 {shape:?}", view.dtype(), view.shape());
    }
    Ok(match bytemuck::try_cast_slice(view.data()) {
        Ok(aligned) => Cow::Borrowed(aligned),
        Err(_) => Cow::Owned(
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        ),
    })
}

/// Named f32 columns, each with its shape, as a safetensors file (`command` names the writer
/// in errors).
pub fn write_columns(
    path: &Path,
    columns: &[(&str, Vec<f32>, Vec<usize>)],
    command: &str,
) -> anyhow::Result<()> {
    let views = columns
        .iter()
        .map(|(name, values, shape)| {
            TensorView::new(Dtype::F32, shape.clone(), bytemuck::cast_slice(values))
                .map(|view| (name.to_string(), view))
                .map_err(|e| anyhow!("{command} dump: {e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, None, path)
        .map_err(|e| anyhow!("{command}: cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_written_are_read_back_and_a_wrong_shape_is_refused() {
        let path =
            std::env::temp_dir().join(format!("bodyguard-tensor-file-{}.safetensors", std::process::id()));
        write_columns(&path, &[("w", vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], vec![2, 3])], "test").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(&*floats(&file, "w", &[2, 3]).unwrap(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let wrong = floats(&file, "w", &[3, 2]).unwrap_err().to_string();
        assert!(wrong.contains("expected F32 [3, 2]"), "{wrong}");
        assert!(floats(&file, "b", &[1]).unwrap_err().to_string().contains("lacks tensor"));
        std::fs::remove_file(path).unwrap();
    }
}
