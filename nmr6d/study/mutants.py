"""The fixed, reviewed list of mutations of ``experiments/mutation_check.py``
(:mod:`nmr6d.study.mutation`): small, plausible bugs in the core, one at a time, each with the
tests meant to notice it.

Each is a real way for the code to go wrong (a dropped term, a sign, an off-by-one, ``<`` for
``<=``, a wrong axis or index, a missing check), none an equivalent rewrite. Snippets are kept
short (one line where that is unique) so that unrelated edits nearby do not break them; when
the code they hit is rewritten, ``check_mutations`` names the mutation whose snippet no longer
applies, and the entry is updated by hand. ``issue=True``: a bug issue 28 lists as one no test
noticed. Test selections are the area's own test files (slow tests of other concerns left out),
so the whole list runs in about a quarter of an hour on 2 cores.
"""

from __future__ import annotations

from nmr6d.study.mutation import Mutation

# -- test selections, by area --------------------------------------------------------------

_K = "tests/test_kernels.py::"
KERNEL_GRAD = (
    _K + "test_uv_gradient_matches_reference_vjp",
    _K + "test_gradient_matches_finite_differences[random-custom]",
    _K + "test_kernel_variants_agree",
    _K + "test_float32_custom_adjoint_matches_generated_and_float64",
    _K + "test_projection_adjoint_matches_generated",
    _K + "test_threads_give_identical_results",
    _K + "test_reused_rasterizer_equals_fresh_ones",
    _K + "test_gradient_matches_finite_differences[car-custom]",
    "tests/test_raster_safety.py::test_logsum_accumulation_equals_product",
    "tests/test_raster_safety.py::test_saturated_pixels_are_one_with_no_gradient",
    "tests/test_bridge.py",
)
SOFT_IOU = (
    _K + "test_soft_iou_kernel_matches_reference",
    _K + "test_gradient_matches_finite_differences[random-custom]",
    _K + "test_batched_views_equal_separate_launches",
    _K + "test_reused_rasterizer_equals_fresh_ones",
    "tests/test_raster_safety.py::test_iou_before_forward_is_a_clear_error",
    "tests/test_refine_grad.py",
    "tests/test_refine.py",
)
GSI = ("tests/test_gsi.py", "tests/test_pipeline.py::test_refine_gsi_only_and_paper")
NMR = ("tests/test_refine.py",
       "tests/test_guarantees.py::test_final_check_keeps_the_start_unless_the_chosen_pose_beats_it",
       "tests/test_pipeline.py::test_refine_detections_improves_iou_and_keeps_bad_ones")
GWME = ("tests/test_ensemble.py",)
FUSION = ("tests/test_fusion.py", "tests/test_refine.py::test_measured_prior",
          "tests/test_guarantees.py::test_a_size_on_a_bin_edge_belongs_to_the_lower_bin",
          "tests/test_guarantees.py::test_cross_fit_scores_each_half_with_the_other_halfs_weights",
          "tests/test_pipeline.py::test_stage_prior_calibration")
_P = "tests/test_pipeline.py::"
_G = "tests/test_guarantees.py::"
RESUME = (
    _P + "test_runner_isolates_errors_resumes_and_matches_processes",
    _P + "test_refine_stage_cli_resume_and_workers",
    _P + "test_run_end_to_end_resumes_and_reruns_from_a_stage",
    _P + "test_a_dying_worker_costs_one_image_not_the_run",
    _P + "test_stage_prior_calibration",
    "tests/test_fusion.py::test_stage_fusion_equals_fusion_afterwards",
    "tests/test_cli_errors.py::test_resume_mismatch",
    "tests/test_stage_identity.py",
    "tests/test_mistakes_outputs.py::test_refine_rerun_with_other_settings",
    "tests/test_mistakes_outputs.py::test_refine_rerun_on_changed_detections",
    "tests/test_mistakes_outputs.py::test_run_rerun_with_the_same_settings_skips_every_stage",
)
STAGE = (_G + "test_top_k_keeps_the_candidate_of_the_best_refined_iou",
         _G + "test_refine_stage_keeps_a_failed_image_in_its_record",
         _P + "test_refine_detections_improves_iou_and_keeps_bad_ones",
         _P + "test_iou_before_is_kept_from_the_first_refining_stage",
         _P + "test_refine_stage_cli_resume_and_workers", _P + "test_refine_gsi_only_and_paper",
         _P + "test_run_gsi_stage_keeps_the_predicted_mesh_with_top_k",
         _P + "test_soft_mask_target", _P + "test_refinable_cars_are_what_the_stage_refines")
DETECTIONS = ("tests/test_detections.py", _P + "test_detections_round_trip",
              _P + "test_detections_errors_name_file_and_field",
              _P + "test_mask_value_ranges", _P + "test_image_detections_frame_defaults",
              _P + "test_paste_probs_equals_the_detectors_paste", _P + "test_soft_mask_target",
              "tests/test_detector.py::test_paste_mask_and_rle",
              "tests/test_detector.py::test_label_euler_branch", "tests/test_formats.py",
              "tests/test_data.py::test_writers_read_back_equal")
METRICS = ("tests/test_metrics.py",)
ABLATION = (_G + "test_ablation_choose_takes_the_best_eligible_setting",)
NATIVE = (_K + "test_hard_cover_equals_hard_mask",
          _K + "test_hard_cover_reused_for_new_poses_and_views", "tests/test_refine.py")
SAFETY = (_G + "test_record_reservation_never_writes_past_the_buffer",
          "tests/test_raster_safety.py",
          _K + "test_pair_records_grow_when_they_do_not_fit")

_SOFT, _PROJ, _IOU = "kernels/soft.py", "kernels/project.py", "kernels/iou.py"

MUTATIONS: tuple[Mutation, ...] = (
    # -- kernels' adjoints: the soft scatter's hand-written adjoint, the projection's ----------
    Mutation("adj-edge-share", "kernels-adjoint", _SOFT,
             "acc[kb] = acc[kb] + sf * wv", "acc[kb] = acc[kb] + (scalar(1.0) - sf) * wv",
             "the edge's far vertex gets the near vertex's share of a pair's gradient",
             KERNEL_GRAD),
    Mutation("adj-drop-da", "kernels-adjoint", _SOFT,
             "g *= A_adj[pp]", "g = A_adj[pp]",
             "the chain rule drops dA/dlogsum (the per-pixel pass's derivative)", KERNEL_GRAD),
    Mutation("adj-no-clamp", "kernels-adjoint", _SOFT,
             "sf = wp.clamp(wp.dot(pa, ed) * ie[ka], scalar(0.0), scalar(1.0))",
             "sf = wp.dot(pa, ed) * ie[ka]",
             "the foot on the edge is not clamped to the segment (a corner pixel's gradient "
             "is the edge line's)", KERNEL_GRAD),
    Mutation("adj-record-factor", "kernels-adjoint", _SOFT,
             "# constant l when it is converted to a float)\n"
             "                            q = nonneg(out)\n"
             "                            rec[q] = vec3(scalar(2.0) * hd[4, l] * inv_sigma,",
             "# constant l when it is converted to a float)\n"
             "                            q = nonneg(out)\n"
             "                            rec[q] = vec3(hd[4, l] * inv_sigma,",
             "the pair record drops the 2 of d(d^2) = 2 q (gradient half its size)", KERNEL_GRAD),
    Mutation("proj-drop-term", "kernels-adjoint", _PROJ,
             "gz = -(gu * p[0] + gv * p[1]) / zc", "gz = -(gu * p[0]) / zc",
             "the projection's depth derivative drops the v term (-fy P_y / z^2)", KERNEL_GRAD),
    Mutation("proj-outer-transposed", "kernels-adjoint", _PROJ,
             "gR += wp.outer(gp, x)", "gR += wp.outer(x, gp)",
             "dL/dR transposed (dL/dP v^T taken as v dL/dP^T): the rotation's gradient is "
             "wrong", KERNEL_GRAD),
    Mutation("proj-chunk-off-by-one", "kernels-adjoint", _PROJ,
             "v1 = wp.min(v0 + chunk, verts.shape[0])",
             "v1 = wp.min(v0 + chunk - 1, verts.shape[0])",
             "each run of vertices of the projection's adjoint skips its last vertex",
             KERNEL_GRAD),
    Mutation("proj-shares-off-by-one", "kernels-adjoint", _PROJ,
             "for c in range(1, uv_adj.shape[0]):", "for c in range(2, uv_adj.shape[0]):",
             "the sum of the thread shares' uv gradients leaves out share 1", KERNEL_GRAD),
    # -- soft IoU ------------------------------------------------------------------------------
    Mutation("iou-union-term", "soft-iou", _IOU,
             "su += wt * (a + m - a * m)", "su += wt * (a + m)",
             "the union forgets to subtract the intersection (A + M instead of A + M - AM)",
             SOFT_IOU),
    Mutation("iou-weight-dropped", "soft-iou", _IOU,
             "si += wt * a * m", "si += a * m",
             "the intersection ignores the pixel weights (occluded pixels count)", SOFT_IOU),
    Mutation("iou-rows-min", "soft-iou", "nmr6d/render/soft.py",
             "dim_s = (nv, int(out.call.views.h.max()))",
             "dim_s = (nv, int(out.call.views.h.min()))",
             "the IoU launch covers the shortest view's rows: taller views lose their bottom "
             "rows", SOFT_IOU),
    Mutation("iou-grad-not-reset", "soft-iou", "nmr6d/render/soft.py",
             "        io.call.out.alpha.grad.zero_()\n", "",
             "dIoU/dA is not reset before a backward: gradients accumulate across steps",
             SOFT_IOU),
    # -- GSI -----------------------------------------------------------------------------------
    Mutation("gsi-fx-fy", "gsi", "nmr6d/refine/gsi.py",
             "z * (vc - K.cy) / K.fy", "z * (vc - K.cy) / K.fx",
             "y from the box centre divides by fx instead of fy", GSI),
    Mutation("gsi-ious-swapped", "gsi", "nmr6d/refine/gsi.py",
             "iou_old, iou_new = native_ious(", "iou_new, iou_old = native_ious(",
             "the old and the candidate state's IoUs swapped: GSI replaces when it gets worse",
             GSI),
    Mutation("gsi-mask-origin", "gsi", "nmr6d/refine/gsi.py",
             "mask_box(c.mask, c.mask_origin)", "mask_box(c.mask)",
             "a car without a detector box centres on its mask's box in the window, not in "
             "the image", GSI),
    Mutation("gsi-skip-candidate", "gsi", "nmr6d/refine/gsi.py",
             "            cand[i] = t0[i]\n", "            continue\n",
             "a skipped car (behind the camera, no box) reports a box-centre candidate of a "
             "zero box", GSI),
    # -- NMR: keep-best, the final check -------------------------------------------------------
    Mutation("nmr-final-check-removed", "nmr-final-check", "nmr6d/refine/core.py",
             "keep = bool(changed[i] and iou1[i] > iou0[i])", "keep = bool(changed[i])",
             "the final check removed: a refined pose is returned even when it is worse than "
             "the start", NMR, issue=True),
    Mutation("nmr-final-check-ties", "nmr-final-check", "nmr6d/refine/core.py",
             "keep = bool(changed[i] and iou1[i] > iou0[i])",
             "keep = bool(changed[i] and iou1[i] >= iou0[i])",
             "the final check keeps a moved pose that only ties the start", NMR),
    Mutation("nmr-keep-last", "nmr-final-check", "nmr6d/refine/core.py",
             "if obj[i] > self.best_obj[i]:", "if obj[i] > -np.inf:",
             "keep-best keeps the last pose instead of the best one", NMR),
    Mutation("nmr-depth-search-worst", "nmr-final-check", "nmr6d/refine/core.py",
             "best = scales[order][np.argmax(ious, 0)]", "best = scales[order][np.argmin(ious, 0)]",
             "the depth search picks the depth of the lowest IoU", NMR),
    # -- GWME ----------------------------------------------------------------------------------
    Mutation("gwme-threshold-strict", "gwme", "nmr6d/ensemble.py",
             "box_ious(boxes[h], boxes[idx]) >= box_iou]",
             "box_ious(boxes[h], boxes[idx]) > box_iou]",
             "a box exactly at the NMS threshold does not join the cluster", GWME),
    Mutation("gwme-worst-duplicate", "gwme", "nmr6d/ensemble.py",
             "best.setdefault(pool[k][0], pool[k])", "best[pool[k][0]] = pool[k]",
             "a model's lowest-IoU duplicate of a car is its member, not its best", GWME),
    Mutation("gwme-mean-denominator", "gwme", "nmr6d/ensemble.py",
             "t = (w[:, None] * ts).sum(axis=0) / w.sum()",
             "t = (w[:, None] * ts).sum(axis=0) / len(w)",
             "the weighted mean divides by the number of models, not the weights' sum", GWME),
    Mutation("gwme-missing-model-votes", "gwme", "nmr6d/ensemble.py",
             "doc.get(image_id) or have[0].replace_detections([])",
             "doc.get(image_id) or have[0]",
             "a model with no entry for an image votes with another model's detections", GWME),
    Mutation("gwme-iou-before-none", "gwme", "nmr6d/ensemble.py",
             "before = vals[j] if d.refine.iou_before is None else d.refine.iou_before",
             "before = d.refine.iou_before",
             "a rendered IoU leaves iou_before empty where the input had none", GWME),
    # -- fusion --------------------------------------------------------------------------------
    Mutation("fusion-weight-formula", "fusion", "nmr6d/refine/fusion.py",
             "(r0[k == b] * d).sum(0) / np.where(den > 0, den, 1.0)",
             "(rf[k == b] * d).sum(0) / np.where(den > 0, den, 1.0)",
             "the least-squares weight uses the fit's residuals: w - 1 instead of w", FUSION),
    Mutation("fusion-weight-on-start", "fusion", "nmr6d/refine/fusion.py",
             "return coords.from_q(q0 + np.asarray(weight, np.float64) * (qf - q0))",
             "return coords.from_q(qf + np.asarray(weight, np.float64) * (q0 - qf))",
             "the weight applies to the start instead of the refined coordinate", FUSION),
    Mutation("fusion-box-short-side", "fusion", "nmr6d/refine/fusion.py",
             "return float(max(u1 - u0, v1 - v0))", "return float(min(u1 - u0, v1 - v0))",
             "a car's size for the bins is its box's short side, not its long side", FUSION),
    Mutation("fusion-keeps-unfused-iou", "fusion", "nmr6d/refine/fusion.py",
             "        dets[j] = dataclasses.replace(\n"
             "            moved[k], refine=dataclasses.replace(moved[k].refine, "
             "iou_after=float(iou[k])))",
             "        dets[j] = moved[k]",
             "a fused detection keeps the unfused pose's IoU", FUSION, issue=True),
    Mutation("fusion-bin-edge", "fusion", "nmr6d/refine/prior.py",
             'np.asarray(sizes, np.float64), "left")', 'np.asarray(sizes, np.float64), "right")',
             "a size exactly at a bin edge goes to the bin above", FUSION, issue=True),
    Mutation("fusion-cross-fit-own-half", "fusion", "nmr6d/study/fusion.py",
             "cal = calibrate(ds, start, refined, refine, halves[1 - k], bins)",
             "cal = calibrate(ds, start, refined, refine, halves[k], bins)",
             "the cross-fit scores each half with the weights fitted on that half", FUSION,
             issue=True),
    # -- runner resume keys, stage keys --------------------------------------------------------
    Mutation("resume-key-ignores-values", "resume-keys", "nmr6d/runner.py",
             "blob = json.dumps(context, sort_keys=True, default=str)",
             "blob = json.dumps(sorted(context), default=str)",
             "the resume key hashes the context's names, not its settings", RESUME, issue=True),
    Mutation("resume-key-not-compared", "resume-keys", "nmr6d/runner.py",
             'doc.get("key") == key and "result" in doc', '"result" in doc',
             "a finished image is resumed whatever context it was computed with", RESUME),
    Mutation("resume-saves-failures", "resume-keys", "nmr6d/runner.py",
             'if stage_dir is None or "error" in result:', "if stage_dir is None:",
             "a failed image is stored as finished and never retried", RESUME),
    Mutation("resume-refine-input-digest", "resume-keys", "nmr6d/refine/stage.py",
             "digest = file_digest(src)\n", 'digest = ""\n',
             "the refine stage's per-process cache of its input ignores the file's content (a "
             "rewritten file is read stale)", RESUME),
    Mutation("resume-from-stage", "resume-keys", "nmr6d/pipeline.py",
             'return name.rpartition("_")[2] == f_index and order(kind) >= order(f_kind)',
             'return name.rpartition("_")[2] == f_index and order(kind) > order(f_kind)',
             "--from refine_0 reruns the stages after refine_0 but not refine_0 itself", RESUME),
    Mutation("outdir-key-ignores-settings", "resume-keys", "nmr6d/outdir.py",
             '"settings": _jsonable(self.settings),', "",
             "a stage identity's key ignores the settings (a rerun with others reuses old "
             "results)", RESUME, issue=True),
    Mutation("outdir-file-digest-is-path", "resume-keys", "nmr6d/outdir.py",
             "        return file_digest(p)\n", "        return os.fspath(p)\n",
             "an input file (detections, checkpoint, calibration) is keyed by its path, not "
             "its content's digest", RESUME, issue=True),
    Mutation("outdir-config-not-settings", "resume-keys", "nmr6d/outdir.py",
             "if (k not in inputs or k in settings_too) and k not in not_settings}",
             "if k not in inputs and k not in not_settings}",
             "the refine stage's key keeps its config's files but drops the config's "
             "settings", RESUME, issue=True),
    Mutation("run-skips-any-finished", "resume-keys", "nmr6d/pipeline.py",
             "if rec is not None and outdir.finished(folder, fn.identity(out=folder, **kw)):",
             "if rec is not None:",
             "run skips a finished stage whatever settings and inputs made it", RESUME,
             issue=True),
    # -- the refine stage ----------------------------------------------------------------------
    Mutation("stage-top-k-worst", "refine-stage", "nmr6d/refine/stage.py",
             "if o.iou_after > cands[best][0].iou_after:",
             "if o.iou_after < cands[best][0].iou_after:",
             "--top-k keeps the candidate mesh of the worst refined IoU", STAGE, issue=True),
    Mutation("stage-drops-failed-image", "refine-stage", "nmr6d/refine/stage.py",
             "            res[iid] = im.replace_detections([d.kept(S_SKIPPED, "
             "f\"error: {r['error']}\")\n"
             "                                              for d in im.detections])\n",
             "",
             "an image that failed is dropped from the stage's outputs instead of kept with "
             "its reason", STAGE, issue=True),
    Mutation("stage-expected-iou-unfused", "refine-stage", "nmr6d/refine/stage.py",
             "        measure = list(range(len(chosen)))\n", "        measure = []\n",
             "--mesh-choice expected records the fitted IoU of a candidate, not the "
             "binarised mask's at the averaged pose", ("tests/test_mesh_expected.py",)),
    Mutation("expected-weights-unnormalised", "refine-stage", "nmr6d/refine/expected.py",
             "    w = w / w.sum()\n", "",
             "the expected translation's weights are not normalised (the mean shrinks "
             "towards the camera)", ("tests/test_mesh_expected.py",)),
    Mutation("stage-iou-before-overwritten", "refine-stage", "nmr6d/refine/stage.py",
             "before = o.iou_start if before is None else before",
             "before = o.iou_start",
             "a later stage overwrites the IoU before the first refinement", STAGE),
    # -- detections format ---------------------------------------------------------------------
    Mutation("det-rle-leading-one", "detections-format", "nmr6d/detections.py",
             "return ([0] + runs) if flat[0] else runs", "return runs",
             "a mask whose first pixel is set is encoded without the leading empty run "
             "(decodes inverted)", DETECTIONS),
    Mutation("det-euler-branch", "detections-format", "nmr6d/detections.py",
             "a, b, c = a + math.pi, math.pi - b, c + math.pi",
             "a, b, c = a + math.pi, b + math.pi, c + math.pi",
             "the labels' Euler branch switch gives another rotation", DETECTIONS),
    Mutation("det-source-zero", "detections-format", "nmr6d/detections.py",
             "if self.source is not None:", "if self.source:",
             "an ensembled detection from model 0 loses its source in the file", DETECTIONS),
    Mutation("det-probs-floor", "detections-format", "nmr6d/detections.py",
             "np.rint(np.asarray(self.mask_probs, np.float64) * 255)",
             "np.floor(np.asarray(self.mask_probs, np.float64) * 255)",
             "mask probabilities are truncated, not rounded, to 8 bits (biased low)", DETECTIONS),
    Mutation("det-full-mask-clip", "detections-format", "nmr6d/detections.py",
             "max(0, min(w, width - u))", "max(0, min(w, height - v))",
             "a mask window at the image's right edge is clipped by the height", DETECTIONS),
    Mutation("det-model-id-range", "detections-format", "nmr6d/formats.py",
             "float(v).is_integer() and 0 <= v < N_CAR_MODELS)",
             "float(v).is_integer() and 0 <= v <= N_CAR_MODELS)",
             "model id 79 (one past the last) is accepted in a pose file", DETECTIONS),
    # -- metrics matching and accumulation -----------------------------------------------------
    Mutation("abs-carryover-always", "metrics", "nmr6d/metrics/a3dp_abs.py",
             "        if not carryover:\n            bs[...], bt[...], br[...] = cs_b, ct_b, "
             "cr_b\n", "",
             "A3DP-Abs: the best-so-far distances carry over from one prediction to the next",
             METRICS),
    Mutation("abs-ignored-walk", "metrics", "nmr6d/metrics/a3dp_abs.py",
             "            ok &= ~tmp\n", "",
             "A3DP-Abs: the walk does not stop at the first ignored GT after an unignored match",
             METRICS),
    Mutation("abs-precision-envelope", "metrics", "nmr6d/metrics/a3dp_abs.py",
             "pr = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]", "pr = pr",
             "A3DP-Abs: precision is not made monotone (COCO's envelope) before sampling",
             METRICS),
    Mutation("abs-padding-counted", "metrics", "nmr6d/metrics/a3dp_abs.py",
             "npig += np.sum(~g_ig & gvalid[:, None, :], axis=(0, 2))",
             "npig += np.sum(~g_ig, axis=(0, 2))",
             "A3DP-Abs: the padding of a batch of images counts as ground truth", METRICS),
    Mutation("rel-gt-reused", "metrics", "nmr6d/metrics/a3dp_rel.py",
             "        removed[ii[tp], kk[tp], j[tp]] = True\n", "",
             "A3DP-Rel: a matched GT is not removed (two predictions match one car)", METRICS),
    Mutation("rel-ap-ties", "metrics", "nmr6d/metrics/a3dp_rel.py",
             "last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]", "last = np.arange(s.size)",
             "A3DP-Rel: equal confidences are not one threshold of the precision curve", METRICS),
    Mutation("rel-ap-scale", "metrics", "nmr6d/metrics/a3dp_rel.py",
             "average_precision(flags[t], scores) * n_tp / n_gt_total",
             "average_precision(flags[t], scores)",
             "A3DP-Rel: the AP is not scaled by the recall n_TP / n_GT", METRICS),
    # -- native IoUs: the coverage pass, the windows' boxes, the IoU's per-pixel terms -----------
    Mutation("cover-no-active-test", "native-iou", "kernels/hard.py",
             "area_eps):\n            return\n        off = views.off[k]",
             "area_eps):\n            pass\n        off = views.off[k]",
             "the coverage pass forgets the active-face test (faces behind znear cover pixels)",
             NATIVE),
    Mutation("cover-band-start", "native-iou", "kernels/hard.py",
             "if nbands > 1:  # (as in zpass)", "if nbands > 2:  # (as in zpass)",
             "the coverage pass's second band starts at the face's first row, not its own",
             NATIVE),
    Mutation("box-principal-point", "native-iou", "nmr6d/refine/windows.py",
             "box = (float(u.min() + K.cx), float(v.min() + K.cy)",
             "box = (float(u.min() + K.cy), float(v.min() + K.cy)",
             "the projected box's left edge is offset by cy instead of cx", NATIVE),
    Mutation("boxes-first-translation", "native-iou", "nmr6d/refine/windows.py",
             "pc = rv + t[:, None]",
             "pc = rv + np.asarray(ts, np.float64).reshape(-1, 3)[0][:, None]",
             "the depth search's projected boxes all take the first translation's", NATIVE),
    Mutation("iou-target-union", "native-iou", "nmr6d/refine/windows.py",
             "self.wm * (1.0 - on) + self.wu * on", "self.wm + self.wu * on",
             "the hard IoU's union keeps the mask-only term where the silhouette covers the "
             "pixel (counted twice)", NATIVE),
    # -- the ablation's choice, the soft kernel's record bound ---------------------------------
    Mutation("ablation-choose-worst", "ablation", "nmr6d/study/ablation.py",
             'best = max(pool, key=lambda n: det[n]["rel"])',
             'best = min(pool, key=lambda n: det[n]["rel"])',
             "the ablation's choose() picks the setting of the worst A3DP-Rel", ABLATION,
             issue=True),
    Mutation("soft-reservation-bound", "raster-safety", _SOFT,
             "if base64 + need > wp.int64(rec.shape[0]):",
             "if base64 > wp.int64(rec.shape[0]):",
             "the record reservation check forgets the face's own slots (a write past the "
             "buffer)", SAFETY, issue=True),
)
