"""The experiments' library side (``experiments/*.py`` are their command lines).

The refiner study on synthetic data (``experiments/refine_synthetic.py``), one job a module, in
the order a study uses them:

| module | job |
|---|---|
| ``perturb`` | start poses and masks the way a detector's heads err (seeded per car) |
| ``pipelines`` | the table rows (optional GSI, then a refiner config) and mask conditions |
| ``records`` | the per-car record, its errors, finite-only statistics |
| ``run`` | every pipeline under every mask condition on one image |
| ``summary`` | per condition and pipeline: errors, IoUs, A3DP, timing, convergence |
| ``bench`` | the timing benchmarks (one car at a 128 px ROI, an image of 10 cars) |
| ``plots`` | IoU-versus-iteration curves, overlays (and the ablation's error CDF) |
| ``report`` | markdown tables, PASS / MISS target lines, output names, JSON form |
| ``config`` | the study's settings (the command line's flags) |
| ``experiment`` | settings in, result and figures out (:func:`run_study`) |

The other experiments:

| module | job |
|---|---|
| ``detector_quality`` | a trained detector's quality on held-out images (``train_detector.py``) |
| ``detector_report`` | its markdown report |
| ``ablation`` | the runs behind the paper's ablation tables (``ablation.py``) |
| ``ablation_report`` | its markdown report, agreement with the paper |
| ``fusion`` | fusion weights measured on a labelled split, the 2-fold cross-fit |
| ``identity`` | the sub-class head per matched car: accuracy, similarity, size, category |
| ``identity_gap`` | the oracle mesh's gap split into size and shape, top-k expected translation |
| ``identity_report`` | the identity diagnosis's report (``identity_diagnosis.py``) |
| ``metrics_bench`` | a seeded A3DP workload and the metrics' timings (``bench_metrics.py``) |
| ``pipeline_bench`` | one timed pass of the pipeline, the CLI's start-up (``bench_pipeline.py``) |
| ``mutation`` | the mutation check: bugs injected into copies of the tree (``mutation_check.py``) |
| ``mutants`` | the mutation check's fixed list of bugs and the tests of each |

Protocols: ``docs/experiments.md``.
"""
