# Stage `drift_pretrain`: DNN1 of cases A, B (LM-trained) and C (random), section 4.5 / 4.5.1.
seeds: ${adaptive.seeds}                        # one DNN1 per case and seed of the adaptive stage
dnn:
  layers: ${paper.ch4.dnn.layers}             # Figure 4-2: 10, 5, 8, 2 neurons
  activations: ${paper.ch4.dnn.activations}   # section 4.5: tansig, logsig, tansig, linear
lm:                                           # section 4.5: Levenberg-Marquardt, MATLAB trainlm
  goal: 1.0e-4     # ours [section 4.5: 1e-3], on [-1, 1]-scaled targets; chosen on the tuning seeds
                   #   with adaptive's retraining design (also its goal; docs/deviations/ch4.md)
  mu: 1.0e-3                                  #   trainlm defaults: initial damping,
  mu_dec: 0.1                                 #   x0.1 after a successful step,
  mu_inc: 10.0                                #   x10 after a failed one,
  mu_max: 1.0e10                              #   stop above 1e10,
  max_fail: 6                                 #   6 consecutive validation failures,
  max_epochs: 1000                            #   1000 epochs
  split: ${paper.ch4.training.split}          #   70 / 15 / 15 random split
trained: [A, B]        # case A: mu = 10 data; case B: mu = 1 data (transfer learning)
random: [C]            # case C: seeded random weights, no pre-training (4.5.1)
random_x_range: 8.0    # ours: case C's input scaling covers |x_i| <= 8; outputs unscaled
