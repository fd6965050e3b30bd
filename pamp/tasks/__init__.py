"""dm_control composer tasks: the stage-1 locomotion MDP and the stage-2 cart-pushing MDP."""
