"""A user's model structure, defined outside kinecal: only the joint offset and the length along z per joint."""
from kinecal.models import Param, Structure, register_model
from kinecal.models import transforms as tf
from kinecal.models.structures import JointOffset


@register_model("test_offsets")
class OffsetsAndLengths(Structure):
    description = "test plugin: joint offset (rz) and z shift per joint"

    def __init__(self, skeleton):
        super().__init__(skeleton)
        for j in skeleton.joints:
            self.params += [Param(f"{j.name}.dz", 0.0, "m"), Param(f"{j.name}.offset", 0.0, "rad")]

    def fk(self, q, P):
        sk = self.skeleton
        T = sk.constants[0]
        for i, j in enumerate(sk.joints):
            T = tf.mul(T, tf.tz(P(j.name + ".dz")), j.motion(q[i] + P(j.name + ".offset")), sk.constants[i + 1])
        return T

    def joint_offsets(self, P):
        """The ``.offset`` parameters are the joint offsets themselves (added to q; nominal 0) [rad, m]."""
        return {j.name: JointOffset(float(P(j.name + ".offset")), f"{j.name}.offset")
                for j in self.skeleton.joints}
