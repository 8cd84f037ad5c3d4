"""A network's input normalisation compiled apart in f32 when OpenVINO runs the rest in bf16.

OpenVINO's CPU plugin (2026.4) runs MVN, the op its ONNX reader makes of an instance or layer
normalisation, many times slower with the bf16 inference hint than in f32, and XFeat normalises
its grey input with one. The plugin keeps no op in f32 on request from Python, so the graph is
cut instead: the ops before the first convolution (the input normalisation) become a head compiled
in f32, the rest a tail compiled with the model's hint and fed the head's output. Both networks
are faster so and closer to f32 (BENCHMARKS.md, "Code choices").
"""
from __future__ import annotations


def split_f32_head(model):
    """(head, tail) ``openvino.Model`` s of a model with static input shapes, or None when its ops
    before the first convolution hold no MVN (nothing to gain) or the rest depends on the input by
    another path than that convolution's data input. ``model`` is left as it was."""
    import openvino as ov
    import openvino.opset13 as opset
    from openvino import passes

    m = model.clone()
    # shapes of a static input fold into constants, so that only the data path links head and tail
    pm = passes.Manager()
    pm.register_pass(passes.ConstantFolding())
    pm.run_passes(m)
    conv = next((op for op in m.get_ordered_ops() if op.get_type_name() == "Convolution"), None)
    if conv is None:
        return None
    src = conv.input(0).get_source_output()
    # the ops the convolution's input comes from, by their unique names: the Python wrappers are
    # made afresh on each access, so their id() can repeat once one is freed and hide an op
    seen, todo, has_mvn = set(), [src.get_node()], False
    while todo:
        node = todo.pop()
        if node.get_name() in seen:
            continue
        seen.add(node.get_name())
        has_mvn |= node.get_type_name() == "MVN"
        todo.extend(i.get_source_output().get_node() for i in node.inputs())
    if not has_mvn or src.get_node().get_type_name() == "Parameter":
        return None
    consumers = list(src.get_target_inputs())
    head = ov.Model([src], m.get_parameters(), "f32_head")
    cut = opset.parameter(src.get_partial_shape(), src.get_element_type(), name="f32_head_output")
    for c in consumers:
        c.replace_source_output(cut.output(0))
    try:
        tail = ov.Model(m.get_results(), [cut], "tail")
    except RuntimeError:                          # the tail still reads the input itself
        return None
    return head, tail
