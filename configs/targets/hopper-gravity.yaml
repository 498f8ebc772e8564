name: hopper-gravity
description: Hopper under 0.5, 1.5 and 1.75 times Earth's gravity (thesis §5.5)
targets:
  - {env: hopper, gravity_scale: [0.5, 1.5, 1.75]}
