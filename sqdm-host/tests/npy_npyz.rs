//! `io::npy` against an independent implementation, the `npyz` crate
//! (see `src/io/npy.rs` for why npyz is not the runtime parser): npyz reads
//! what `write_npy` writes, and `read_npy` reads what npyz writes, for
//! every dtype and order `io::npy` supports.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use npyz::WriterBuilder;
use sqdm_host::io::npy::{encode_npy, parse_npy, NpyDtype};
use sqdm_host::io::Map2;
use std::path::Path;

const L: f64 = 600e-10;

fn sample() -> Map2 {
    Map2::from_fn(5, 3, L, L * 0.6, |x, y| {
        -1.3 + 0.001 * x as f64 + 0.1 * y as f64
    })
    .unwrap()
}

#[test]
fn npyz_reads_what_we_write() {
    let m = sample();
    for dt in [NpyDtype::F8Le, NpyDtype::F8Be] {
        let b = encode_npy(&m, dt);
        let f = npyz::NpyFile::new(&b[..]).unwrap();
        assert_eq!(f.shape(), &[3, 5]);
        assert_eq!(f.order(), npyz::Order::C);
        assert_eq!(f.dtype().descr(), format!("'{}'", dt.descr()));
        let v: Vec<f64> = f.into_vec().unwrap();
        assert_eq!(v, m.data());
    }
    for dt in [NpyDtype::F4Le, NpyDtype::F4Be] {
        let b = encode_npy(&m, dt);
        let v: Vec<f32> = npyz::NpyFile::new(&b[..]).unwrap().into_vec().unwrap();
        let want: Vec<f32> = m.data().iter().map(|&x| x as f32).collect();
        assert_eq!(v, want);
    }
}

fn npyz_bytes<T: npyz::Serialize + Copy>(
    descr: &str,
    order: npyz::Order,
    shape: &[u64],
    data: &[T],
) -> Vec<u8> {
    let mut buf = Vec::new();
    {
        let mut w = npyz::WriteOptions::new()
            .dtype(npyz::DType::Plain(descr.parse().unwrap()))
            .shape(shape)
            .order(order)
            .writer(&mut buf)
            .begin_nd()
            .unwrap();
        w.extend(data.iter().copied()).unwrap();
        w.finish().unwrap();
    }
    buf
}

#[test]
fn we_read_what_npyz_writes() {
    // [[1, 2, 3], [4, 5, 6]] as C order and as Fortran order.
    let c = [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0];
    let f = [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0];
    let want = Map2::new(3, 2, c.to_vec(), L, L).unwrap();
    for descr in ["<f8", ">f8"] {
        let b = npyz_bytes(descr, npyz::Order::C, &[2, 3], &c);
        assert_eq!(
            parse_npy(Path::new("c.npy"), &b, L, L).unwrap(),
            want,
            "{descr}"
        );
        let b = npyz_bytes(descr, npyz::Order::Fortran, &[2, 3], &f);
        assert_eq!(
            parse_npy(Path::new("f.npy"), &b, L, L).unwrap(),
            want,
            "{descr} F"
        );
    }
    let c32: Vec<f32> = c.iter().map(|&v| v as f32).collect();
    for descr in ["<f4", ">f4"] {
        let b = npyz_bytes(descr, npyz::Order::C, &[2, 3], &c32);
        assert_eq!(
            parse_npy(Path::new("c.npy"), &b, L, L).unwrap(),
            want,
            "{descr}"
        );
    }
    // The fixture truth maps, written by NumPy itself.
    let truth = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nanonis/synthetic/grid_vneg_min.npy");
    let bytes = std::fs::read(&truth).unwrap();
    let ours = parse_npy(&truth, &bytes, L, L).unwrap();
    let theirs: Vec<f64> = npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap();
    assert_eq!(ours.shape(), (16, 16));
    assert_eq!(ours.data(), &theirs[..]);
}
