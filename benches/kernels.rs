//! Criterion benches of the hot kernels: coarse coding, one tick of each solver (the plant moved one
//! lattice step, warm start, residual 1e-8), and the interneuron flows around the plant.
//!
//! `cargo bench --bench kernels` (add `-- --quick` for a short run).

use criterion::{criterion_group, criterion_main, Criterion};
use neuropilot::model::coding::{Blob, CoarseCoder};
use neuropilot::model::field::ExternalFlow;
use neuropilot::model::grid::Discretization;
use neuropilot::model::interneuron::{InterneuronOutputs, Rectification};
use neuropilot::model::relax::problem::Problem;
use neuropilot::model::relax::{solver_by_name, RelaxOptions};
use std::hint::black_box;

fn coding(c: &mut Criterion) {
    let p = Problem::random(&[256, 256], 0.2, 1).unwrap();
    let coder = CoarseCoder::default();
    let q = p.lattice.centre_vec(p.path[0]);
    let mut blob = Blob::default();
    c.bench_function("coarse coding 2-D 256²", |b| {
        b.iter(|| coder.code(&p.lattice, &p.space, "state", black_box(&q), &mut blob))
    });
    let p6 = Problem::random(&[6; 6], 0.2, 1).unwrap();
    let q6 = p6.lattice.centre_vec(p6.path[0]);
    c.bench_function("coarse coding 6-D 6^6", |b| {
        b.iter(|| coder.code(&p6.lattice, &p6.space, "state", black_box(&q6), &mut blob))
    });
}

fn ticks(c: &mut Criterion) {
    let coder = CoarseCoder::default();
    let opts = RelaxOptions {
        tolerance: 1e-8,
        max_iterations: 10_000_000,
        max_work: 0,
    };
    for (cells, solvers) in [
        (vec![32, 32], vec!["recurrent", "cg", "direct", "multigrid"]),
        (vec![256, 256], vec!["cg", "direct", "multigrid"]),
        (vec![8; 5], vec!["cg", "direct", "multigrid"]),
    ] {
        let p = Problem::random(&cells, 0.2, 1).unwrap();
        let mut flows = [ExternalFlow::default(), ExternalFlow::default()];
        p.flow_at(&coder, 0, &mut flows[0], true).unwrap();
        p.flow_at(&coder, 1, &mut flows[1], true).unwrap();
        for name in solvers {
            let mut s = solver_by_name(name, &p.space, cells.len()).unwrap();
            s.prepare(&p.space).unwrap();
            let mut sigma = vec![0.0; p.space.len()];
            s.relax(&p.space, &flows[0].rhs, &mut sigma, &opts).unwrap();
            let mut k = 0;
            c.bench_function(&format!("tick {name} {cells:?}"), |b| {
                b.iter(|| {
                    k += 1;
                    s.relax(&p.space, &flows[k % 2].rhs, &mut sigma, &opts)
                        .unwrap()
                })
            });
        }
    }
}

fn interneurons(c: &mut Criterion) {
    let p = Problem::random(&[256, 256], 0.2, 1).unwrap();
    let coder = CoarseCoder::default();
    let mut flow = ExternalFlow::default();
    p.flow_at(&coder, 0, &mut flow, true).unwrap();
    let mut s = solver_by_name("direct", &p.space, 2).unwrap();
    let mut sigma = vec![0.0; p.space.len()];
    s.relax(&p.space, &flow.rhs, &mut sigma, &RelaxOptions::default())
        .unwrap();
    let mut out = InterneuronOutputs::default();
    c.bench_function("interneuron flows 2-D 256²", |b| {
        b.iter(|| {
            out.compute(
                &p.lattice,
                &p.space,
                black_box(&sigma),
                &flow.start,
                Rectification::Signed,
            )
        })
    });
}

criterion_group!(benches, coding, ticks, interneurons);
criterion_main!(benches);
