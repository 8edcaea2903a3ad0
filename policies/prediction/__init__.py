"""Trajectory predictors for the observed agents: constant velocity and a learned ("inferred") one."""

from marl_crowd.policies.prediction.build import PREDICTORS, Predictor, build_predictor
from marl_crowd.policies.prediction.constant_velocity import ConstantVelocityPredictor, constant_velocity
from marl_crowd.policies.prediction.learned import LearnedPredictor, PredictorNet, PredictorSpec, read_predictor_file
from marl_crowd.policies.prediction.trajectories import PredictorSamples, Trajectories, displacement_error

__all__ = [
    "PREDICTORS",
    "ConstantVelocityPredictor",
    "LearnedPredictor",
    "Predictor",
    "PredictorNet",
    "PredictorSamples",
    "PredictorSpec",
    "Trajectories",
    "build_predictor",
    "constant_velocity",
    "displacement_error",
    "read_predictor_file",
]
