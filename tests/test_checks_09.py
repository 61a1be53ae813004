"""Checks of exercises 09: the fused EMA (bit for bit, no loop) and FLOPs by hand."""
import torch
from torch.utils.flop_counter import FlopCounterMode

from minivitrl.learner.bench import conv2d_flops
from minivitrl.checks.lesson09 import SmallCNN
from minivitrl.utils import soft_update

from _checks import both_directions, never_says


def ema_foreach(net, target, tau):
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), tau)


def ema_foreach_tuples(net, target, tau):
    online, targets = tuple(net.parameters()), tuple(target.parameters())
    with torch.no_grad():
        torch._foreach_lerp_(targets, online, tau)


def ema_foreach_star(net, target, tau):
    targets, online = [*target.parameters()], [*net.parameters()]
    with torch.no_grad():
        torch._foreach_lerp_(targets, online, tau)


def ema_foreach_scalar_list(net, target, tau):
    targets = list(target.parameters())
    with torch.no_grad():
        torch._foreach_lerp_(targets, list(net.parameters()), torch.tensor(tau).item())


def ema_comprehension(net, target, tau):
    with torch.no_grad():
        [t.lerp_(o, tau) for t, o in zip(target.parameters(), net.parameters())]


def ema_copy(net, target, tau):
    with torch.no_grad():
        torch._foreach_copy_(list(target.parameters()), list(net.parameters()))


def ema_mul_add(net, target, tau):
    with torch.no_grad():
        t = list(target.parameters())
        torch._foreach_mul_(t, 1 - tau)
        torch._foreach_add_(t, list(net.parameters()), alpha=tau)


def ema_swapped(net, target, tau):
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), 1 - tau)


def ema_loop(net, target, tau):
    with torch.no_grad():
        for t, o in zip(target.parameters(), net.parameters()):
            t.lerp_(o, tau)


def ema_out_of_place(net, target, tau):
    with torch.no_grad():
        torch._foreach_lerp(list(target.parameters()), list(net.parameters()), tau)


def ema_moves_online(net, target, tau):
    with torch.no_grad():
        torch._foreach_lerp_(list(net.parameters()), list(target.parameters()), tau)


def conv(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * ((h - kh) // stride + 1) * ((w - kw) // stride + 1) * c_in * kh * kw


def conv_macs(x_shape, w_shape, stride):
    return conv(x_shape, w_shape, stride) // 2


def conv_input_size(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * h * w * c_in * kh * kw


def conv_no_channels(x_shape, w_shape, stride):
    return conv(x_shape, w_shape, stride) // x_shape[1]


def _layers(batch, size):
    first = conv((batch, 9, size, size), (8, 9, 3, 3), 2)
    s1 = (size - 3) // 2 + 1
    second = conv((batch, 8, s1, s1), (8, 8, 3, 3), 1)
    fc = 2 * batch * 8 * (s1 - 2) ** 2 * 4
    return first, second, fc


def conv_prod(x_shape, w_shape, stride):
    import math
    out = [(x_shape[2] - w_shape[2]) // stride + 1, (x_shape[3] - w_shape[3]) // stride + 1]
    return 2 * x_shape[0] * math.prod(w_shape) * math.prod(out)


def conv_per_output(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    outputs = b * w_shape[0] * len(range(0, h - w_shape[2] + 1, stride)) * len(range(0, w - w_shape[3] + 1, stride))
    return outputs * 2 * c_in * w_shape[2] * w_shape[3]


def conv_one_sample(x_shape, w_shape, stride):
    return conv((1, *x_shape[1:]), w_shape, stride)


def conv_no_taps(x_shape, w_shape, stride):
    return conv(x_shape, (*w_shape[:2], 1, 1), 1) * 0 + conv(x_shape, w_shape, stride) // (w_shape[2] * w_shape[3])


def conv_floor_division(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * (h // stride) * (w // stride) * c_in * kh * kw


def step_from_library(batch, size):
    first = conv2d_flops((batch, 9, size, size), (8, 9, 3, 3), 2)
    side = (size - 3) // 2 + 1
    rest = conv2d_flops((batch, 8, side, side), (8, 8, 3, 3)) + 2 * batch * 8 * (side - 2) ** 2 * 4
    return first + first + 3 * rest


def step_three_minus_first(batch, size):
    first, second, fc = _layers(batch, size)
    return 3 * (first + second + fc) - first


def step_loop(batch, size):
    total, side, needs_input_grad = 0, size, False
    for c_in, stride in ((9, 2), (8, 1)):
        f = conv((batch, c_in, side, side), (8, c_in, 3, 3), stride)
        total += f * (3 if needs_input_grad else 2)
        side, needs_input_grad = (side - 3) // stride + 1, True
    return total + 3 * 2 * batch * 8 * side * side * 4


def step_two_forwards(batch, size):
    return 2 * sum(_layers(batch, size))


def step_no_linear(batch, size):
    first, second, fc = _layers(batch, size)
    return 2 * first + 3 * second


def step_first_frozen(batch, size):
    first, second, fc = _layers(batch, size)
    return first + 3 * (second + fc)


def step_wrong_side(batch, size):
    first, second, fc = _layers(batch, size + 2)
    return 2 * first + 3 * (second + fc)


def step(batch, size):
    first, second, fc = _layers(batch, size)
    return 2 * first + 3 * (second + fc)  # the first layer's input needs no gradient


def step_forward_only(batch, size):
    return sum(_layers(batch, size))


def step_three_forwards(batch, size):
    return 3 * sum(_layers(batch, size))


CORRECT = {
    "check_soft_update_foreach": [soft_update, ema_foreach, ema_foreach_tuples, ema_foreach_star,
                                  ema_foreach_scalar_list],
    "check_conv2d_flops": [conv2d_flops, conv, conv_prod, conv_per_output],
    "check_train_step_flops": [step, step_from_library, step_three_minus_first, step_loop],
}

WRONG = [
    ("check_soft_update_foreach", ema_mul_add, "other rounding"),
    ("check_soft_update_foreach", ema_swapped, "instead of tau"),
    ("check_soft_update_foreach", ema_loop, "it uses a for loop"),
    ("check_soft_update_foreach", ema_out_of_place, "target did not change: update its tensors in place"),
    ("check_soft_update_foreach", ema_moves_online, "net (the online network) was changed"),
    ("check_soft_update_foreach", ema_comprehension, "a list comprehension"),
    ("check_soft_update_foreach", ema_copy, "moves each target tensor a fraction tau"),
    ("check_conv2d_flops", conv_macs, "each counts 2 FLOPs"),
    ("check_conv2d_flops", conv_input_size, "the input's height and width"),
    ("check_conv2d_flops", conv_no_channels, "no input channels"),
    ("check_conv2d_flops", conv_one_sample, "multiply by the batch size"),
    ("check_conv2d_flops", conv_no_taps, "no kernel taps"),
    ("check_conv2d_flops", conv_floor_division, "output size H // stride"),
    ("check_train_step_flops", step_forward_only, "the forward pass alone"),
    ("check_train_step_flops", step_three_forwards, "the first layer's input needs no gradient"),
    ("check_train_step_flops", step_two_forwards, "2 x forward"),
    ("check_train_step_flops", step_no_linear, "leaves out the Linear"),
    ("check_train_step_flops", step_first_frozen, "its weights still need their gradient"),
    ("check_train_step_flops", step_wrong_side, "expected"),
]

# ---------------------------------------------------------------- new slips, named in every case

def conv_bias(x_shape, w_shape, stride):
    """One more add per output, for a bias these convolutions do not have."""
    b, c_in, h, w = x_shape
    outputs = b * w_shape[0] * ((h - w_shape[2]) // stride + 1) * ((w - w_shape[3]) // stride + 1)
    return conv(x_shape, w_shape, stride) + outputs


def conv_plus_one_inside(x_shape, w_shape, stride):
    """(H - kh + 1) // stride: the + 1 before the division (once reported as a batch mistake)."""
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * ((h - kh + 1) // stride) * ((w - kw + 1) // stride) * c_in * kh * kw


def conv_adds_one_fewer(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    outputs = b * c_out * ((h - kh) // stride + 1) * ((w - kw) // stride + 1)
    return outputs * (2 * c_in * kh * kw - 1)


def conv_macs_of_one_sample(x_shape, w_shape, stride):
    """Two slips at once: multiply-adds, and one sample."""
    return conv((1, *x_shape[1:]), w_shape, stride) // 2


def conv_same_padding(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    ho, wo = (h + 2 * (kh // 2) - kh) // stride + 1, (w + 2 * (kw // 2) - kw) // stride + 1
    return 2 * b * c_out * ho * wo * c_in * kh * kw


def conv_kernel_axes_swapped(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * ((h - kw) // stride + 1) * ((w - kh) // stride + 1) * c_in * kh * kw


def conv_square_kernel(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    k = w_shape[2]
    return 2 * b * w_shape[0] * ((h - k) // stride + 1) * ((w - w_shape[3]) // stride + 1) * c_in * k * k


def conv_true_division(x_shape, w_shape, stride):
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * ((h - kh) / stride + 1) * ((w - kw) / stride + 1) * c_in * kh * kw


def conv_numpy(x_shape, w_shape, stride):
    """Correct: np.prod of the factors (a NumPy integer)."""
    import numpy as np
    out = [(x_shape[i + 2] - w_shape[i + 2]) // stride + 1 for i in range(2)]
    return np.prod([2, x_shape[0], w_shape[0], *out, *w_shape[1:]], dtype=np.int64)


def conv_from_the_counter(x_shape, w_shape, stride):
    """Correct: ask FlopCounterMode, on meta tensors."""
    with FlopCounterMode(display=False) as counter:
        torch.nn.functional.conv2d(torch.empty(x_shape, device="meta"), torch.empty(w_shape, device="meta"), stride=stride)
    return counter.get_total_flops()


def step_macs(batch, size):
    return step(batch, size) // 2


def step_relu_counted(batch, size):
    s1 = (size - 3) // 2 + 1
    return step(batch, size) + batch * 8 * s1 * s1 + batch * 8 * (s1 - 2) ** 2


def step_bias_counted(batch, size):
    s1 = (size - 3) // 2 + 1
    return step(batch, size) + batch * 8 * s1 * s1 + batch * 8 * (s1 - 2) ** 2 + batch * 4


def step_padded(batch, size):
    """Sides of a padded ('same') convolution: 20 -> 10 -> 10."""
    s1 = (size - 1) // 2 + 1
    first = 2 * batch * 8 * s1 * s1 * 9 * 9
    second = 2 * batch * 8 * s1 * s1 * 8 * 9
    return 2 * first + 3 * (second + 2 * batch * 8 * s1 * s1 * 4)


def step_backward_only(batch, size):
    first, second, fc = _layers(batch, size)
    return first + 2 * (second + fc)


def step_second_conv_weight_only(batch, size):
    first, second, fc = _layers(batch, size)
    return 2 * first + 2 * second + 3 * fc


def step_forward_macs(batch, size):
    """Two slips: the forward alone, counted in multiply-adds."""
    return sum(_layers(batch, size)) // 2


def step_by_counter(batch, size):
    """Correct: count the real step on meta tensors, as the library's count_flops does."""
    with torch.device("meta"):
        net = SmallCNN(size)
        x = torch.empty(batch, 9, size, size)
    with FlopCounterMode(display=False) as counter:
        net(x).square().sum().backward()
    return counter.get_total_flops()


def step_layer_table(batch, size):
    """Correct: a table of (forward FLOPs, times counted)."""
    s1 = (size - 3) // 2 + 1
    s2 = s1 - 2
    table = [(2 * batch * 8 * s1 ** 2 * 81, 2), (2 * batch * 8 * s2 ** 2 * 72, 3), (2 * batch * 8 * s2 ** 2 * 4, 3)]
    return sum(f * t for f, t in table)


CORRECT["check_conv2d_flops"] += [conv_numpy, conv_from_the_counter]
CORRECT["check_train_step_flops"] += [step_by_counter, step_layer_table]

WRONG += [
    ("check_conv2d_flops", conv_bias, "a bias add per output"),
    ("check_conv2d_flops", conv_plus_one_inside, "the + 1 comes after the division"),
    ("check_conv2d_flops", conv_adds_one_fewer, "one add fewer than products"),
    ("check_conv2d_flops", conv_macs_of_one_sample, "each counts 2 FLOPs (a multiply and an add); and one sample"),
    ("check_conv2d_flops", conv_same_padding, "padding kh // 2 assumed"),
    ("check_conv2d_flops", conv_kernel_axes_swapped, "kh and kw swapped"),
    ("check_conv2d_flops", conv_square_kernel, "a square kernel assumed"),
    ("check_conv2d_flops", conv_true_division, "with true division"),
    ("check_train_step_flops", step_macs, "the multiply-adds: each counts 2 FLOPs"),
    ("check_train_step_flops", step_relu_counted, "the ReLUs counted"),
    ("check_train_step_flops", step_bias_counted, "a bias add per output counted"),
    ("check_train_step_flops", step_padded, "padding kh // 2 assumed"),
    ("check_train_step_flops", step_backward_only, "the backward pass alone"),
    ("check_train_step_flops", step_second_conv_weight_only, "the second convolution's backward as 1 x its forward"),
    ("check_train_step_flops", step_forward_macs, "the forward pass alone: the backward pass computes gradients too; "
                                                  "and the multiply-adds"),
]


def ema_reduce(net, target, tau):
    """The per-tensor loop hidden in functools.reduce."""
    import functools
    with torch.no_grad():
        functools.reduce(lambda _, pair: pair[0].lerp_(pair[1], tau), zip(target.parameters(), net.parameters()), None)


def ema_map(net, target, tau):
    with torch.no_grad():
        list(map(lambda t, o: t.lerp_(o, tau), target.parameters(), net.parameters()))


WRONG += [
    ("check_soft_update_foreach", ema_reduce, "functools.reduce(...)"),
    ("check_soft_update_foreach", ema_map, "map(...), which calls a Python function once per element"),
]

MISLEADING = [
    ("check_conv2d_flops", conv_plus_one_inside, "the + 1 comes after the division", ["one sample", "batch size"]),
    ("check_conv2d_flops", conv_bias, "a bias add per output", ["one sample", "the right count"]),
    ("check_train_step_flops", step_padded, "padding kh // 2 assumed", ["2 x forward", "Linear layer"]),
]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)
test_not_misleading = never_says(MISLEADING)


def test_conv2d_flops_is_what_the_counter_counts():
    for xs, ws, s in [((3, 9, 84, 84), (32, 9, 3, 3), 2), ((2, 5, 13, 8), (7, 5, 4, 2), 3)]:
        with FlopCounterMode(display=False) as counter:
            torch.nn.functional.conv2d(torch.zeros(xs), torch.zeros(ws), stride=s)
        assert conv2d_flops(xs, ws, s) == counter.get_total_flops()


def test_the_small_cnn_has_the_shapes_the_exercise_states():
    net = SmallCNN(20)
    assert net(torch.zeros(2, 9, 20, 20)).shape == (2, 4)
    assert net.fc.in_features == 8 * 7 * 7  # 20 -> 9 (stride 2) -> 7
