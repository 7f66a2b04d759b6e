# Section 4.2: CRAIL's six modules on HalfCheetah, torso mass x3 at a frame.
# The paper changes it at 5M of 10M+ steps; here at half the budget unless set.
name: mass_change
modules: [sac-nn, sac-rbf, dpg-nn, dpg-rbf, reinforce-nn, reinforce-rbf]
fixed: []
mode: stepwise
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
value_loss: ${agent.value_loss}
mass_change_fraction: 0.5      # when mass_change.frame is null: change at this fraction of collector.total_frames
