"""Simulation, robot, task and the ``KukaPick-v0`` gymnasium environment."""

from kukapick.envs.camera import DETECTOR_CAMERA, OBSERVER_CAMERA, Camera, CameraFrame, Lighting
from kukapick.envs.kuka_pick_env import ACTION_NAMES, KukaPickEnv
from kukapick.envs.task import OBJECT_CLASSES

__all__ = ["ACTION_NAMES", "DETECTOR_CAMERA", "OBJECT_CLASSES", "OBSERVER_CAMERA", "Camera", "CameraFrame", "Lighting",
           "KukaPickEnv"]
