//! ParaVLA and GSR model layer (T5, DINOv2, the flow-matching expert, checkpoints, tokenizer) on `engine`. Not built yet: see the T5, DINOv2 and ParaVLA issues.
