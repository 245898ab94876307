//! The per-step operations of the 500 Hz loop (`lift_into`, `step_lifted_into`, `output_into`, a delay
//! push) allocate nothing: the per-thread counting allocator proves it.

use swab_common::koopman::*;
use swab_test_support::allocations;

#[test]
fn loop_operations_do_not_allocate() {
    let data: Vec<f64> = (0..400).map(|i| ((i * 37 % 101) as f64 / 50.0) - 1.0).collect();
    let rbf = ObservableSpec::rbf_from_data(
        &data,
        4,
        8,
        Placement::KMeansPlusPlus { iters: 10 },
        WidthRule::MedianCentreDistance { factor: 1.0 },
        1,
    )
    .unwrap();
    let mut spec = LiftingSpec::combined_control(4, Some(Scaler::fit(&data, 4).unwrap()), rbf);
    spec.observables.push(ObservableSpec::random_fourier(4, 4, 1.0, 2).unwrap());
    spec.observables.push(ObservableSpec::Fourier { dims: 2, harmonics: 2, period: 6.0 });
    spec.observables.push(ObservableSpec::Delays { lags: 1 });
    let lifting = Lifting::new(spec.clone()).unwrap();
    let stacked = DelayStack::stack_trajectory(&data, 4, 1).unwrap();
    let mut acc = EdmdAccumulator::new(EdmdConfig::new(spec, 1)).unwrap();
    let u: Vec<f64> = (0..stacked.len() / 8 - 1).map(|k| (k as f64 * 0.3).sin()).collect();
    acc.push_trajectory(&stacked, &u, None).unwrap();
    let model = acc.fit(&FitOptions { tikhonov: 1e-6, ..FitOptions::default() }).unwrap();

    let mut z = vec![0.0; lifting.dim()];
    let mut zn = vec![0.0; lifting.dim()];
    let mut y = vec![0.0; model.output_dim()];
    let mut ds = DelayStack::new(4, 1);
    let ((), counts) = allocations(|| {
        for k in 0..100 {
            ds.push(&data[(k % 90) * 4..(k % 90) * 4 + 4]).unwrap();
            lifting.lift_into(ds.stacked(), &mut z);
            model.step_lifted_into(&z, &[0.1], &mut zn).unwrap();
            model.output_into(&zn, &mut y).unwrap();
        }
    });
    assert_eq!(counts.total(), 0, "the loop operations allocated: {counts:?}");
    assert!(y.iter().all(|v| v.is_finite()));
    // The counter works: a Vec allocates.
    let (v, counts) = allocations(|| std::iter::repeat_n(1.0, 3).collect::<Vec<f64>>());
    assert!(counts.allocs > 0 && v.len() == 3);
}
