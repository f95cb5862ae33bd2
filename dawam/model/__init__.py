"""DA-WAM model: V-JEPA 2.1-compatible ViT encoder, LoRA, EMA target, E_tau, P_phi, S_psi and proposals."""

from dawam.model.checkpoint import CheckpointError, load_vjepa_checkpoint, select_encoder_state
from dawam.model.config import ModelConfig, tiny_model_config, vitl_model_config
from dawam.model.dawam import DAWAM, ModelOutput, PlanOutput, Proposals, SceneEncoding
from dawam.model.lora import inject_lora, load_lora_state_dict, lora_state_dict
from dawam.model.vit import VisionTransformer

__all__ = [
    "DAWAM", "CheckpointError", "ModelConfig", "ModelOutput", "PlanOutput", "Proposals", "SceneEncoding",
    "VisionTransformer", "inject_lora", "load_lora_state_dict", "load_vjepa_checkpoint", "lora_state_dict",
    "select_encoder_state", "tiny_model_config", "vitl_model_config",
]
