"""Trajectory predictors for the observed agents: constant velocity and a learned ("inferred") one."""

from policies.prediction.build import PREDICTORS, build_predictor
from policies.prediction.constant_velocity import ConstantVelocityPredictor, constant_velocity
from policies.prediction.learned import LearnedPredictor, PredictorNet, PredictorSpec, read_predictor_file
from policies.prediction.trajectories import PredictorSamples, Trajectories, displacement_error

__all__ = [
    "PREDICTORS", "ConstantVelocityPredictor", "LearnedPredictor", "PredictorNet", "PredictorSamples",
    "PredictorSpec", "Trajectories", "build_predictor", "constant_velocity", "displacement_error",
    "read_predictor_file",
]
