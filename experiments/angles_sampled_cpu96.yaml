# The angles study's variant at a finer heightmap (issue 15): the likeliest cause of ours for success not
# rising with the angles sampled at cpu scale (64 px, 7 mm a pixel, a block's short side 4-6 pixels) is
# that the teacher cannot tell one angle's grasp from another's. The same study with every stage rebuilt
# at scale cpu96 (the cpu preset with a 96 px heightmap: 4.7 mm a pixel, a short side 6-9 pixels; the
# paper's is 338 px): dataset, bank, proxy, all-labels teacher, one 64-angle labelling pass, students
# K = 1, 4, 16, 64, the same judged pairs. The networks see a rotation-padded 160 px square (cpu: 96 px),
# about 2.8 times the network work of the cpu study: three to four hours on 2 cores from nothing.
#   ablations sweep experiments/angles_sampled_cpu96.yaml
name: angles_sampled_cpu96
description: >
  The angles study at a 96 px heightmap (scale cpu96): one teacher (all human labels); pseudo-labels from
  K angles sampled uniformly from the 64 grid for K = 1, 4, 16, 64; one student per K, judged by paired
  simulated picks on a bank of bin states and by the affordance proxy.
scale: cpu96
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
    # One teacher pass for every label set (as in angles_sampled.yaml, whose stages this file repeats at
    # another scale; no other cpu96 study shares it yet): a scene's K angles are the first K of one draw
    # of 64, so each K below is what its own pseudo_label trial would give.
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
