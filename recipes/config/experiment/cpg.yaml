# Section 4.3: REINFORCE on BASE / WIDE / DEEP (Table 3) plus a Hopf-oscillator CPG, episodic.
name: cpg
modules: [reinforce-base, reinforce-wide, reinforce-deep]
fixed: [cpg]
mode: episodic
bc_coef: ${agent.bc_coef}
weighting: ${agent.weighting}
