//! Seeder side: one seeding raft (both readings) ranked against every candidate code of
//! a 3,000-grower farm over 10 passes at 16 floats and 10 at 128, as the seeder does it:
//! a running average of distances per candidate, then the ranking.
//!
//! Reads the codes faiss ranks in `python -m nqr_train.bench ranking` (`NQR_BENCH_CODES`,
//! written by `python -m nqr_train.bench codes`; `scripts/bench` does both).

use std::fs::File;

use criterion::{Criterion, criterion_group, criterion_main};
use ndarray::Array2;
use ndarray_npy::NpzReader;
use nqr_core::ensemble::{RunningDistances, l2};

fn ranking(c: &mut Criterion) {
    let path = std::env::var("NQR_BENCH_CODES")
        .expect("set NQR_BENCH_CODES to an .npz of codes (scripts/bench makes one)");
    let mut z = NpzReader::new(File::open(&path).expect("codes file")).expect("npz");
    let passes: Vec<(Array2<f32>, Array2<f32>)> = (0..20)
        .map(|p| {
            let q: Array2<f32> = z.by_name(&format!("query_{p}.npy")).expect("query");
            let g: Array2<f32> = z
                .by_name(&format!("candidates_{p}.npy"))
                .expect("candidates");
            (q, g)
        })
        .collect();
    let n = passes[0].1.nrows();
    let mut group = c.benchmark_group("ranking");
    group.bench_function(format!("{n}_candidates_20_passes"), |b| {
        b.iter(|| {
            let mut acc = RunningDistances::new(n);
            for (q, g) in &passes {
                let (q0, q1) = (q.row(0), q.row(1));
                let (q0, q1) = (q0.as_slice().unwrap(), q1.as_slice().unwrap());
                for (i, row) in g.outer_iter().enumerate() {
                    let row = row.as_slice().unwrap();
                    acc.add(i, [l2(q0, row), l2(q1, row)]);
                }
            }
            acc.ranking()
        })
    });
    group.finish();
}

criterion_group!(benches, ranking);
criterion_main!(benches);
