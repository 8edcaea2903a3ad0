"""Everything that maps an observation to an action: pedestrian models and robot controllers."""
