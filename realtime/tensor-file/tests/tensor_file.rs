//! The tensor file reader and writer: a round trip, files exchanged with the reference
//! safetensors implementation both ways, and every kind of bad file refused with an error
//! naming it (truncated, not safetensors, a forged header, no metadata, a wrong type or
//! shape, NaN), never a panic.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tensor_file::{Dtype, TensorFileError, TensorReader, TensorSpec, TensorWriter, write_tensors};

#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct Meta {
    format: String,
    count: usize,
}

fn meta() -> Meta {
    Meta {
        format: "test/v1".into(),
        count: 3,
    }
}

struct Dir(PathBuf);

impl Dir {
    fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("tensor-file-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn written(path: &Path) {
    let mut w = TensorWriter::new();
    w.f64("targets", vec![3, 2], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        .f32("weight", vec![2, 2], &[0.5, -0.5, 1.5, 2.5]);
    w.write("model", path, &meta()).unwrap();
}

#[test]
fn a_written_file_reads_back_and_the_reference_implementation_reads_it() {
    let dir = Dir::new("roundtrip");
    let path = dir.path("m.safetensors");
    written(&path);
    let mut r = TensorReader::open("model", &path).unwrap();
    assert_eq!(r.metadata::<Meta>().unwrap(), meta());
    assert_eq!(r.shape("weight").unwrap(), [2, 2]);
    assert_eq!(r.f32("weight", &[2, 2]).unwrap(), [0.5, -0.5, 1.5, 2.5]);
    assert_eq!(
        r.f64("targets", &[3, 2]).unwrap(),
        [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    );
    // The reference reads the same tensors and metadata.
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let weight = st.tensor("weight").unwrap();
    assert_eq!(weight.dtype(), safetensors::Dtype::F32);
    assert_eq!(weight.shape(), [2, 2]);
    assert_eq!(
        weight.data(),
        [0.5f32, -0.5, 1.5, 2.5].map(f32::to_le_bytes).concat()
    );
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let json = &header.metadata().as_ref().unwrap()["vocam"];
    assert_eq!(serde_json::from_str::<Meta>(json).unwrap(), meta());
}

#[test]
fn a_file_the_reference_implementation_wrote_reads() {
    let dir = Dir::new("reference");
    let path = dir.path("r.safetensors");
    let data: Vec<u8> = [1u16, 2, 65535]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::U16, vec![3], &data).unwrap();
    let header = HashMap::from([("vocam".to_string(), serde_json::to_string(&meta()).unwrap())]);
    std::fs::write(
        &path,
        safetensors::serialize([("depth", view)], Some(header)).unwrap(),
    )
    .unwrap();
    let mut r = TensorReader::open("image set", &path).unwrap();
    assert_eq!(r.metadata::<Meta>().unwrap(), meta());
    assert_eq!(r.u16("depth", &[3]).unwrap(), [1, 2, 65535]);
}

#[test]
fn a_streamed_file_is_the_same_as_one_from_memory() {
    let dir = Dir::new("streamed");
    let (a, b) = (dir.path("a.safetensors"), dir.path("b.safetensors"));
    written(&a);
    let specs = [
        TensorSpec::new("targets", Dtype::F64, vec![3, 2]),
        TensorSpec::new("weight", Dtype::F32, vec![2, 2]),
    ];
    write_tensors("model", &b, &meta(), &specs, |out| {
        for v in [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0] {
            out.write_all(&v.to_le_bytes())?;
        }
        for v in [0.5f32, -0.5, 1.5, 2.5] {
            out.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

fn open_err(bytes: &[u8]) -> TensorFileError {
    let path = Path::new("bad.safetensors");
    match TensorReader::from_bytes("model", path, bytes.to_vec()) {
        Err(e) => e,
        Ok(_) => panic!("read"),
    }
}

#[test]
fn bad_files_are_refused_naming_the_file() {
    let dir = Dir::new("bad");
    let path = dir.path("m.safetensors");
    written(&path);
    let good = std::fs::read(&path).unwrap();
    // Not safetensors at all, and a header length larger than the file.
    for bytes in [&b"hello"[..], &[0xff; 16][..], &good[..12]] {
        let e = open_err(bytes);
        assert!(matches!(e, TensorFileError::NotSafetensors { .. }), "{e}");
        assert!(e.to_string().contains("bad.safetensors"), "{e}");
    }
    // Truncated in the data: the header reads, the tensor does not fit.
    let mut r = TensorReader::from_bytes("model", &path, good[..good.len() - 4].to_vec()).unwrap();
    let e = r.f32("weight", &[2, 2]).unwrap_err();
    assert!(matches!(e, TensorFileError::Place { .. }), "{e}");
    assert!(e.to_string().contains("truncated or corrupt"), "{e}");
    // A wrong type or shape, a missing tensor.
    let mut r = TensorReader::open("model", &path).unwrap();
    let e = r.f32("targets", &[3, 2]).unwrap_err();
    assert!(
        e.to_string().contains("is F64 [3, 2], expected F32 [3, 2]"),
        "{e}"
    );
    let e = r.f32("weight", &[4]).unwrap_err();
    assert!(matches!(e, TensorFileError::Shape { .. }), "{e}");
    let e = r.f32("bias", &[2]).unwrap_err();
    assert!(e.to_string().contains("no tensor 'bias'"), "{e}");
    // No metadata; metadata of another kind.
    let data = 1.0f32.to_le_bytes();
    let view =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &data).unwrap();
    let bare = safetensors::serialize([("w", view.clone())], None).unwrap();
    let r = TensorReader::from_bytes("model", &path, bare).unwrap();
    let e = r.metadata::<Meta>().unwrap_err();
    assert!(e.to_string().contains("not a vocam model"), "{e}");
    let other = HashMap::from([("vocam".to_string(), "{\"format\": 3}".to_string())]);
    let r = TensorReader::from_bytes(
        "model",
        &path,
        safetensors::serialize([("w", view)], Some(other)).unwrap(),
    )
    .unwrap();
    assert!(matches!(
        r.metadata::<Meta>(),
        Err(TensorFileError::Metadata { .. })
    ));
    // NaN, and a file that could not be written.
    let nan = dir.path("nan.safetensors");
    let mut w = TensorWriter::new();
    w.f32("w", vec![3], &[1.0, f32::NAN, 2.0]);
    w.write("model", &nan, &meta()).unwrap();
    let e = TensorReader::open("model", &nan)
        .unwrap()
        .f32("w", &[3])
        .unwrap_err();
    assert!(
        e.to_string().contains("NaN or infinite values (element 1)"),
        "{e}"
    );
    // A folder that cannot be made (under a file): refused as a write.
    let e = w
        .write("model", &nan.join("below/m.safetensors"), &meta())
        .unwrap_err();
    assert!(matches!(e, TensorFileError::Write { .. }), "{e}");
    // A stream that writes less than its header promises, a name given twice: refused,
    // and nothing left at the path.
    let short = dir.path("short.safetensors");
    let spec = [TensorSpec::new("w", Dtype::F32, vec![2])];
    let e = write_tensors("model", &short, &meta(), &spec, |out| {
        out.write_all(&[0; 4])
    })
    .unwrap_err();
    assert!(
        matches!(e, TensorFileError::Write { .. }) && e.to_string().contains("the header says 8"),
        "{e}"
    );
    assert!(!short.exists());
    let twice = [spec[0].clone(), spec[0].clone()];
    let e = write_tensors("model", &short, &meta(), &twice, |out| {
        out.write_all(&[0; 16])
    })
    .unwrap_err();
    assert!(e.to_string().contains("named twice"), "{e}");
    // A writer given fewer values than its shape says.
    let mut w = TensorWriter::new();
    w.f32("w", vec![4], &[1.0]);
    assert!(matches!(
        w.write("model", &nan, &meta()),
        Err(TensorFileError::Shape { .. })
    ));
}
