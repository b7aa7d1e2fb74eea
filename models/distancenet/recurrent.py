"""DistanceNet's recurrent part (Kreuzig et al., CVPR-W 2019, Sec. 3.2): the encoder features of the 9 pairs, one
pair per time step, go through two (bidirectional) LSTM layers of 800 units with dropout 0.3 between and after the
layers; the model is many-to-one: only the output after the last step is used (the distance from the first to the
last frame). The RCNN layout follows DeepVO (Wang et al., ICRA 2017), which the paper builds on.
"""

import torch
from torch import nn


def pool_features(features: torch.Tensor, pool: str) -> torch.Tensor:
    """(N, S, C, h, w) encoder maps -> (N, S, F) LSTM inputs: flattened (paper: F = 1024*4*12) or averaged (F = C)."""
    if pool == "flatten":
        return features.flatten(2)
    return features.mean(dim=(-2, -1))


class TraveledDistanceRNN(nn.Module):
    """Many-to-one LSTM over the pair sequence: (N, S, F) -> (N, hidden * directions).

    readout "last": the LSTM output at the last step, as the paper describes; with a bidirectional LSTM its
    backward half has seen only the last pair. readout "final_states": the final hidden state of each direction
    (forward after step S, backward after step 1), so both halves have seen the whole window.
    """

    def __init__(self, in_features, hidden=800, layers=2, bidirectional=True, dropout=0.3, readout="last"):
        super().__init__()
        self.readout = readout
        self.lstm = nn.LSTM(in_features, hidden, num_layers=layers, batch_first=True, bidirectional=bidirectional,
                            dropout=dropout if layers > 1 else 0.0)  # nn.LSTM's dropout acts between layers
        self.dropout = nn.Dropout(dropout)  # ... and this one after the last layer
        self.out_features = hidden * (2 if bidirectional else 1)

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        if sequence.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            # CPU autocast hands nn.LSTM to oneDNN in bfloat16, and torch 2.13's oneDNN has no such primitive on
            # some x86 CPUs ("could not create a primitive descriptor for the LSTM forward propagation
            # primitive"). The LSTM is a small part of a step, so on the CPU it always runs in float32.
            with torch.autocast("cpu", enabled=False):
                outputs, (h_n, _) = self.lstm(sequence.float())
        else:
            outputs, (h_n, _) = self.lstm(sequence)
        if self.readout == "last":
            summary = outputs[:, -1]
        else:
            directions = 2 if self.lstm.bidirectional else 1
            summary = h_n.view(self.lstm.num_layers, directions, *h_n.shape[1:])[-1]
            summary = summary.transpose(0, 1).flatten(1)
        return self.dropout(summary)
