import torch

from optimizer.device import upload
from optimizer.profiling.host_sync import HostSyncAudit


def _kinds(audit):
    return sorted((kind, n) for _, kind, _, n in audit.where())


def test_the_audit_names_each_kind_of_sync_and_its_source_line():
    x = torch.arange(6.0)
    with HostSyncAudit("cpu") as audit:
        float(x[0])  # read
        x.tolist()  # read
        torch.nonzero(x > 2)  # shape
        x[x > 2]  # shape: boolean mask
        torch.repeat_interleave(
            x, torch.tensor([1, 2, 0, 1, 1, 1])
        )  # shape (the counts live on the host here)
        torch.tensor([1.0, 2.0], device="cpu")  # upload: host data to the compute device
        x.to("cpu")  # upload, blocking
    assert _kinds(audit) == [
        ("read", 1),
        ("read", 1),
        ("shape", 1),
        ("shape", 1),
        ("shape", 1),
        ("upload", 1),
        ("upload", 1),
    ]
    assert all(where.startswith("test_host_sync.py:") for _, _, where, _ in audit.where())


def test_what_does_not_make_the_host_wait_is_not_counted():
    x = torch.arange(6.0)
    with HostSyncAudit("cpu") as audit:
        upload(torch.ones(3), torch.device("cpu"))  # non-blocking
        torch.tensor([1.0, 2.0])  # host data staying on the host
        torch.full((3,), 2.0, device="cpu")  # filled on the device
        x[1:3] * 2  # integer indexing, arithmetic
        torch.where(x > 2, x, 0.0)  # fixed size
        torch.repeat_interleave(x, torch.ones(6, dtype=torch.long), output_size=6)
        x.to(torch.float64)  # a dtype change only
    assert audit.count() == 0, audit.where()


def test_the_audit_attributes_calls_to_the_stage_being_run():
    audit = HostSyncAudit("cpu")
    with audit:
        audit.stage = "render"
        torch.nonzero(torch.ones(3))
        audit.stage, audit.enabled = "draw", False
        float(torch.ones(1))
    assert audit.by_stage() == {"render": {"shape": 1}}


class _ReadsInBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x * 2

    @staticmethod
    def backward(ctx, grad):
        return grad * float(grad.sum())  # a read only autograd runs


def test_the_operator_layer_sees_backward_and_nested_calls():
    x = torch.arange(6.0, requires_grad=True)
    with HostSyncAudit("cpu") as audit:
        audit.stage = "backward"
        x[x.detach() > 2].sum().backward()  # forward: one boolean index; its backward scatters
        _ReadsInBackward.apply(x).sum().backward()  # backward: a read
        f"{x.detach()[0]:.2f}"  # formatting: a read
    kinds = audit.by_stage()["backward"]
    assert kinds["read"] >= 2 and kinds["shape"] >= 1
    names = " ".join(where for _, _, where, _ in audit.where())
    assert "aten::_local_scalar_dense" in names  # the backward's read, seen underneath
    # a call recorded by the function layer is not counted again underneath
    with HostSyncAudit("cpu") as once:
        float(torch.ones(1))
    assert once.count() == 1
