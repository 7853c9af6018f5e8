//! Seeder side: the guesses for seeding rafts left without a decision
//! (`ensemble::assign_ranked`), which the seeder recomputes on the tick after any
//! change. One Kuhn-Munkres over them all: every undecided raft ranks 20 grow rafts of
//! a window that slides along the farm, so all of them chain into one group.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use nqr_core::ensemble::{GUESS_RANKS, assign_ranked};

/// `rafts` rankings of GUESS_RANKS grow rafts each, nearest first, drawn from a window
/// of 2 * GUESS_RANKS grow rafts starting at the raft's own position: neighbours share
/// most of their grow rafts.
fn chained(rafts: usize) -> Vec<Vec<(usize, f32)>> {
    let mut state = 0x9e37_79b9_7f4a_7c15_u64; // xorshift: fixed data, no dependency
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    (0..rafts)
        .map(|r| {
            let mut window: Vec<usize> = (r..r + 2 * GUESS_RANKS).collect();
            for i in (1..window.len()).rev() {
                window.swap(i, (next() % (i as u64 + 1)) as usize);
            }
            let mut ranked: Vec<(usize, f32)> = window[..GUESS_RANKS]
                .iter()
                .map(|&g| (g, (next() % 1_000_000) as f32 / 1e6 + 0.5))
                .collect();
            ranked.sort_by(|a, b| a.1.total_cmp(&b.1));
            ranked
        })
        .collect()
}

fn guesses(c: &mut Criterion) {
    let mut group = c.benchmark_group("guesses_one_group");
    group.sample_size(10);
    for rafts in [10, 100, 300, 1000] {
        let rankings = chained(rafts);
        group.bench_with_input(BenchmarkId::from_parameter(rafts), &rankings, |b, r| {
            b.iter(|| assign_ranked(r))
        });
    }
    group.finish();
}

criterion_group!(benches, guesses);
criterion_main!(benches);
