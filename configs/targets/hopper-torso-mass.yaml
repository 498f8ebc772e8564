name: hopper-torso-mass
description: Hopper torso mass 1 to 8 kg (thesis §5.3.1; the v5 source torso is 3.67 kg)
targets:
  - {env: hopper, torso_mass: [1, 2, 3, 4, 5, 6, 7, 8]}
