name: hopper-friction
description: >-
  Hopper floor friction at 0.5x to 1.5x the v5 foot-floor contact's 2 (not in the thesis; the kind
  of friction sweep RARL evaluated)
targets:
  - {env: hopper, friction: [1, 1.5, 2.5, 3]}
