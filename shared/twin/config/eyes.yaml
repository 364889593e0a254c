# Named eyes. Every parameter not listed is drawn from the eye's seed (config.random_eye_params).
# eye1..eye3: the trial eyes (and held-out test eyes); train*: training eyes only.
eyes:
  eye1: {seed: 101}
  eye2: {seed: 202}
  eye3: {seed: 303}
  train1: {seed: 1001}
  train2: {seed: 1002}
  train3: {seed: 1003}
  train4: {seed: 1004}
  train5: {seed: 1005}
  train6: {seed: 1006}
  train7: {seed: 1007}
  train8: {seed: 1008}
