# The quickstart study: the whole Grasping Student pipeline once, small, on the embedded default.
#   ablations sweep experiments/quickstart.yaml            (what `make quickstart` runs)
#   ablations sweep experiments/quickstart.yaml --scale cpu  (larger images and nets, longer)
# Every stage is real: pybullet scenes, trained networks, picks in the simulator.
name: quickstart
description: >
  Collect pybullet scenes with scripted labellers, train the affordance proxy, train the teacher at two
  label fractions, pseudo-label every scene with the teacher, train the student, and judge teacher and
  student by simulated picks: episodes with 95% intervals, and paired picks on a bank of bin states.
scale: smoke
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 80, n_robot: 80}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.25, 1.0]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    # ray_data: stream the scenes through a pool of labelling workers, as `auto` does for large sets.
    params: {angles_sampled: 16, top_n: 1, engine: ray_data}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  maps:
    step: grasping.studies:affordance_maps
    needs: [data, teacher, student]
    # each student's and its teacher's maps on the same validation scenes, for the report to draw
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student]
    # the paper's protocol: episodes that clear the bin, every model on the same episodes
    params: {mode: episodes, picks: 40, models: [teacher, student], record_episodes: 1}
    resources: {cpus: 1, actors: auto}
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 60, stride: 2}
    resources: {cpus: 1, actors: auto}
  paired:
    step: grasping.studies:evaluate_in_sim
    needs: [teacher, student, bank]
    # every model picks once from each banked bin state: outcomes paired by state
    params: {mode: bank, models: [teacher, student]}
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, evaluate, paired]
