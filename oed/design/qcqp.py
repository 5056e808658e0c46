class QCQPOptions: pass
def solve_qcqp(*a, **k): raise NotImplementedError
