"""The networks: DiFF and temporal DiFF, their encoder, KAN layers, kernels and neighbour search, the
part track, and FLOT. Nothing here imports the predict, training or evaluation layers."""
