# A prior and a learner: the shipped Hopf CPG (docs/cpg.md) beside the modern SAC module, stepwise.
# The SAC module learns from every transition, the CPG's included, with the BC term towards the mixture.
# Score the modules with one critic (agent.mixing_source=arbiter, docs/learner.md) or with their own
# values (the paper's Eq. 2); agent.hold_steps=k keeps a selected module for k steps, so the CPG's gait
# is not cut at every step (experiment.mode=episodic: one module per episode, Alg. 2).
name: cpg_sac
modules: [sac2-nn256]
fixed: [cpg]
mode: stepwise
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
# the CPG's V (Eq. 7) on windows weighted by min(1, rho), as in the cpg experiment (docs/losses.md)
value_loss: weighted
