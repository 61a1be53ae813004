"""Checks of exercises 09: the fused EMA (bit for bit, no loop) and FLOPs by hand."""
import torch
from torch.utils.flop_counter import FlopCounterMode

from minivitrl.bench import conv2d_flops
from minivitrl.checks.lesson09 import SmallCNN
from minivitrl.utils import soft_update

from _checks import both_directions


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
    ("check_conv2d_flops", conv_floor_division, "(h - kh) // stride + 1"),
    ("check_train_step_flops", step_forward_only, "the forward pass alone"),
    ("check_train_step_flops", step_three_forwards, "the first layer's input needs no gradient"),
    ("check_train_step_flops", step_two_forwards, "2 x forward"),
    ("check_train_step_flops", step_no_linear, "leaves out the Linear"),
    ("check_train_step_flops", step_first_frozen, "its weights still need their gradient"),
    ("check_train_step_flops", step_wrong_side, "expected"),
]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)


def test_conv2d_flops_is_what_the_counter_counts():
    for xs, ws, s in [((3, 9, 84, 84), (32, 9, 3, 3), 2), ((2, 5, 13, 8), (7, 5, 4, 2), 3)]:
        with FlopCounterMode(display=False) as counter:
            torch.nn.functional.conv2d(torch.zeros(xs), torch.zeros(ws), stride=s)
        assert conv2d_flops(xs, ws, s) == counter.get_total_flops()


def test_the_small_cnn_has_the_shapes_the_exercise_states():
    net = SmallCNN(20)
    assert net(torch.zeros(2, 9, 20, 20)).shape == (2, 4)
    assert net.fc.in_features == 8 * 7 * 7  # 20 -> 9 (stride 2) -> 7
