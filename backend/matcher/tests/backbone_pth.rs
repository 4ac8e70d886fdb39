//! Loading a PyTorch `.pth` checkpoint (zip + pickle, state dict under `"model"`, with the
//! `layer_rn` aliases sharing storage like `torch.save` writes them). The file is generated here
//! from the tiny fixture's tensors, then the backbone built from it must equal the one built from
//! `model.safetensors`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::fixture_dir;

use std::io::Write;

use candle_core::{Device, Tensor};
use mnav_matcher::{Mast3rBackbone, Mast3rConfig, Mast3rWeights, layer_rn_alias};

/// Minimal pickle (protocol 2) writer for a torch state dict.
struct Pickle(Vec<u8>);

impl Pickle {
    fn op(&mut self, b: u8) {
        self.0.push(b);
    }
    fn unicode(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
    }
    fn int(&mut self, v: usize) {
        self.0.push(b'J');
        self.0.extend_from_slice(&(v as i32).to_le_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend_from_slice(module.as_bytes());
        self.0.push(b'\n');
        self.0.extend_from_slice(name.as_bytes());
        self.0.push(b'\n');
    }
    fn int_tuple(&mut self, v: &[usize]) {
        self.op(b'(');
        for &x in v {
            self.int(x);
        }
        self.op(b't');
    }
    fn tensor(&mut self, storage_key: &str, numel: usize, dims: &[usize]) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.op(b'(');
        // persistent id ('storage', FloatStorage, key, 'cpu', numel)
        self.op(b'(');
        self.unicode("storage");
        self.global("torch", "FloatStorage");
        self.unicode(storage_key);
        self.unicode("cpu");
        self.int(numel);
        self.op(b't');
        self.op(b'Q');
        self.int(0);
        self.int_tuple(dims);
        let mut strides = vec![1usize; dims.len()];
        for i in (0..dims.len().saturating_sub(1)).rev() {
            strides[i] = strides[i + 1] * dims[i + 1];
        }
        self.int_tuple(&strides);
        self.op(0x89); // requires_grad = False
        self.global("collections", "OrderedDict");
        self.op(b')');
        self.op(b'R');
        self.op(b't');
        self.op(b'R');
    }
}

fn write_pth(path: &std::path::Path, tensors: &[(String, Tensor)]) {
    let mut storages: Vec<(String, Vec<u8>)> = Vec::new();
    let mut pk = Pickle(vec![0x80, 0x02]);
    pk.op(b'}');
    pk.op(b'(');
    pk.unicode("model");
    pk.op(b'}');
    pk.op(b'(');
    for (name, t) in tensors {
        let key = storages.len().to_string();
        let data = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        pk.unicode(name);
        pk.tensor(&key, data.len(), t.dims());
        // torch.save stores the alias as a second view of the same storage.
        if let Some(alias) = layer_rn_alias(name) {
            pk.unicode(&alias);
            pk.tensor(&key, data.len(), t.dims());
        }
        storages.push((key, bytes));
    }
    pk.op(b'u');
    // "args": an argparse.Namespace, as in the released checkpoint.
    pk.unicode("args");
    pk.global("argparse", "Namespace");
    pk.op(b')');
    pk.op(0x81);
    pk.op(b'}');
    pk.op(b'(');
    pk.unicode("model");
    pk.unicode("AsymmetricMASt3R(tiny)");
    pk.op(b'u');
    pk.op(b'b');
    pk.op(b'u');
    pk.op(b'.');

    let file = std::fs::File::create(path).unwrap();
    let mut zip = zip::ZipWriter::new(file);
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    zip.start_file("archive/data.pkl", opts).unwrap();
    zip.write_all(&pk.0).unwrap();
    zip.start_file("archive/byteorder", opts).unwrap();
    zip.write_all(b"little").unwrap();
    for (key, bytes) in &storages {
        zip.start_file(format!("archive/data/{key}"), opts).unwrap();
        zip.write_all(bytes).unwrap();
    }
    zip.start_file("archive/version", opts).unwrap();
    zip.write_all(b"3\n").unwrap();
    zip.finish().unwrap();
}

#[test]
fn pth_checkpoint_loads_like_safetensors() {
    let Some(dir) = fixture_dir() else {
        return;
    };
    let st = Mast3rWeights::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let mut tensors: Vec<(String, Tensor)> = st
        .names()
        .into_iter()
        .map(|n| (n.to_string(), st.get(n).unwrap()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));

    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("tiny_checkpoint.pth");
    write_pth(&path, &tensors);

    let pth = Mast3rWeights::load(&path, &Device::Cpu).unwrap();
    // 373 stored tensors + 8 layer_rn aliases, as in a torch state dict.
    assert_eq!(pth.len(), 381);
    for (name, t) in &tensors {
        let got = pth.get(name).unwrap();
        assert_eq!(got.dims(), t.dims(), "{name}");
        assert_eq!(
            got.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "{name}"
        );
    }
    assert!(pth.contains("downstream_head2.dpt.scratch.layer_rn.2.weight"));

    let cfg = Mast3rConfig::tiny_fixture();
    let a = Mast3rBackbone::load(&cfg, &st).unwrap();
    let b = Mast3rBackbone::load(&cfg, &pth).unwrap();
    let img = Tensor::randn(0f32, 1f32, (1, 3, 32, 48), &Device::Cpu).unwrap();
    let img2 = Tensor::randn(0f32, 1f32, (1, 3, 48, 32), &Device::Cpu).unwrap();
    let (a1, a2) = a.forward(&img, &img2).unwrap();
    let (b1, b2) = b.forward(&img, &img2).unwrap();
    for (x, y) in a1
        .hidden
        .iter()
        .chain(&a2.hidden)
        .zip(b1.hidden.iter().chain(&b2.hidden))
    {
        let d = common::max_abs(x, y);
        assert_eq!(d, 0.0);
    }
}
