"""The TransFusionOdom network (paper Sec. III.B-E): backbone, fusion, heads, model-info."""

from transfusionodom.model.network import (TransFusionOdom, build_model, group_modalities,
                                           in_channels_from_config, model_from_config)

__all__ = ["TransFusionOdom", "build_model", "group_modalities", "in_channels_from_config", "model_from_config"]
