# @package env
# Physics modes whose dynamics conflict: the same balance task, then with the cart's motor
# reversed (actuator gear x -1). With the mode hidden, the action that saves the pole in one mode
# drops it in the other: one policy cannot serve both, so fine-tuning must forget.
sequence: reversed_actuator
tasks:
  - cartpole-balance
  - {base: cartpole-balance, actuator_gear_scale: -1.0, name: cartpole-balance_reversed}
frames_per_task: 12000   # the same 24 000-frame stream as the default sequence
