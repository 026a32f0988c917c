# The study's synthetic identity-noise experiments as one declared set of noise settings
# (STUDY.md §3; TRACKING.md §4). Included by catalog.yaml; `lyftprep build --noise NAME` builds one.
#
# 1. The sweep: chance of an identity switch per track from 0 to 20 %, one switched timestamp (mode 1).
# 2. The modes at 1 %: one switched timestamp (1), two consecutive ones (2), a switch to the end of the scene (N).
settings:
  - idswitch-p0-1
  - idswitch-p0.002-1
  - idswitch-p0.005-1
  - idswitch-p0.008-1
  - idswitch-p0.01-1
  - idswitch-p0.02-1
  - idswitch-p0.05-1
  - idswitch-p0.1-1
  - idswitch-p0.2-1
  - idswitch-p0.01-2
  - idswitch-p0.01-N
