# Student success by the number of angles the teacher scores when it labels a scene (the paper's table
# "student-angles-sampled": 1, 2, 4, ..., 64 of the 64 grid), teacher trained on all labels. Judged by
# the affordance proxy (both protocols: the human's angle and the teacher's choice among its K) and, as
# the primary measurement, by paired simulated picks: every student and the teacher pick once from each
# of the same 1 000 banked bin states (stage judged). K = 1, 4, 16, 64 (the paper's 2, 8 and 32 are left
# out to fit the two-hour budget of the whole set on 2 cores; add them to the grid, nothing else changes).
#   ablations sweep experiments/angles_sampled.yaml
name: angles_sampled
description: >
  One teacher (all human labels); pseudo-labels from K angles sampled uniformly from the 64 grid for
  K = 1, 4, 16, 64; one student per K, judged by paired simulated picks on a bank of bin states and by
  the affordance proxy.
scale: cpu
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 2000, n_robot: 3000}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    params: {label_fraction: 1.0}
  label_sets:
    # One teacher pass for every label set of the angles and top-n studies: a scene's K angles are the
    # first K of one draw of 64 and top-n picks are greedy, so each (K, n) below is what its own
    # pseudo_label trial would give (the trial is shared by every study that names it the same way).
    step: grasping.studies:label_sets
    needs: [data, teacher]
    params: {angle_counts: [1, 2, 4, 8, 16, 32, 64], top_n: 4}
    resources: {cpus: 2}  # every later stage waits for it: its pool takes both cores of a laptop
  pseudo_labels:
    step: grasping.studies:select_pseudo_labels
    needs: [data, label_sets]
    params: {top_n: 1}
    grid: {angles_sampled: [1, 4, 16, 64]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank, teacher]
    gather: [student]
    params:
      mode: bank
      models: [teacher, student]
      score_with_proxy: true
      # the paper's finding: success rises with the angles sampled (each difference reads first - second)
      pairs:
        - [student:angles_sampled:4, student:angles_sampled:1]
        - [student:angles_sampled:16, student:angles_sampled:4]
        - [student:angles_sampled:64, student:angles_sampled:16]
        - [student:angles_sampled:64, student:angles_sampled:1]
        - [student:angles_sampled:16, teacher]
    resources: {cpus: 1, actors: auto}
summary: [pseudo_labels, student, judged]
