name: humanoid-delivery
description: Humanoid carrying a 5 kg box in its right hand (thesis §5.3.2, Table 5.4)
targets:
  - {env: humanoid, delivery_mass: 5}
