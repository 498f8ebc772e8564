name: humanoid-friction
description: Humanoid on a floor of tangential friction 3, 3.5 and 4 (source 1; thesis §5.4)
targets:
  - {env: humanoid, friction: [3, 3.5, 4]}
