name: humanoid-gravity
description: Humanoid under 0.5, 1.5 and 1.75 times Earth's gravity (thesis §5.5)
targets:
  - {env: humanoid, gravity_scale: [0.5, 1.5, 1.75]}
