# Replicate 0 of label_fraction.yaml at the fractions where its verdicts stand or fall (0.05 and 0.1:
# student above teacher; 1.0: student level with its teacher, and the 10-fold pair 0.1/1.0), judged on
# the same bank as label_fraction_replicates.yaml (replicate 1), so the two replicates pair state by state.
# Its teachers, pseudo-labels and students are label_fraction.yaml's trials (same stages, same keys): run
# after it, this file trains nothing; run alone, it is the part of the label-fraction study that the
# verdicts need, in about a third of its time. Every pick is in the judged run's outcomes.parquet.
#   ablations sweep experiments/label_fraction_decisive.yaml
#   ablations runs label_fraction_decisive
name: label_fraction_decisive
description: >
  Replicate 0 of the teacher/student pair at label fractions 0.05, 0.1 and 1.0 (label_fraction.yaml's
  trials), judged by paired simulated picks on the 1 000-state bank shared with the replicates study.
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
    grid: {label_fraction: [0.05, 0.1, 1.0]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  maps:
    step: grasping.studies:affordance_maps
    needs: [data, teacher, student]
    # each student's and its teacher's maps on the same validation scenes (the entropy-drop verdict)
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, student]
    params:
      mode: bank
      models: [teacher, student]
      score_with_proxy: true
      pairs:
        - [student:label_fraction:0.05, teacher:label_fraction:0.05]
        - [student:label_fraction:0.1, teacher:label_fraction:0.1]
        - [student:label_fraction:1, teacher:label_fraction:1]
        - [student:label_fraction:0.1, teacher:label_fraction:1]
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, maps, judged]
