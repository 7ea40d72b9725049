"""The SAC teacher: brax SAC training, checkpoint IO and the ``Teacher`` policy."""

from mjx_octo.teacher.checkpoint import NetworkSpec, TeacherCheckpointError
from mjx_octo.teacher.evaluate import EpisodeStats, evaluate_teacher, make_teacher_evaluator, summarize
from mjx_octo.teacher.policy import Teacher, load_teacher, make_teacher, save_teacher
from mjx_octo.teacher.sac import SacConfig, TrainResult, train

__all__ = [
    "EpisodeStats", "NetworkSpec", "SacConfig", "Teacher", "TeacherCheckpointError", "TrainResult",
    "evaluate_teacher", "load_teacher", "make_teacher", "make_teacher_evaluator", "save_teacher",
    "summarize", "train",
]
