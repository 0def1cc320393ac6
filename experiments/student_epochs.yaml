# The variant for the 10-fold claim where it does not reproduce (student at 0.1 of the labels against the
# teacher at all of them: below zero in every replicate): students trained longer. At cpu scale a student
# trains 2 epochs (the paper's: 30, as its teacher); the likeliest cause of ours is that the student has
# not learned all that its 3 863 pseudo-labelled scenes can teach. A student at 0.1 trained 8 epochs (four
# times the steps) on the same pseudo-labels, beside the 2-epoch student and both teachers of
# label_fraction_decisive.yaml (replicate 0; same keys, so nothing but the longer student and the judging
# runs after it), judged by paired picks on the same 1 000-state bank. Teachers are not trained longer: they already have a floor of 300 steps and
# validate each epoch, and the question is whether the student's side of the pair is short of training.
#   ablations sweep experiments/student_epochs.yaml
name: student_epochs
description: >
  Students at label fraction 0.1 trained 2 and 8 epochs on one set of pseudo-labels, against the
  teachers at 0.1 and 1.0 (replicate 0), judged by paired simulated picks on the shared bank.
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
    grid: {label_fraction: [0.1, 1.0]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
    exclude: [{label_fraction: 1.0}]
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  student_long:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    grid: {epochs: [8]}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, student, student_long]
    params:
      mode: bank
      models: [teacher, student, student_long]
      score_with_proxy: true
      pairs:
        - [student:label_fraction:0.1, teacher:label_fraction:1]
        - [student_long:label_fraction:0.1:epochs:8, teacher:label_fraction:1]
        - [student_long:label_fraction:0.1:epochs:8, student:label_fraction:0.1]
        - [student:label_fraction:0.1, teacher:label_fraction:0.1]
        - [student_long:label_fraction:0.1:epochs:8, teacher:label_fraction:0.1]
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, student_long, judged]
