name: humanoid-morphology
description: Tall (one upper-waist segment added) and short (removed) humanoid (thesis §5.3.2)
targets:
  - {env: humanoid, morphology: [tall, short]}
