//! The JSON schemas of the channels (draft 2020-12 style, as Foxglove's own).
use serde_json::{json, Value};

fn time() -> Value {
    json!({"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}})
}

fn pose() -> Value {
    json!({"title": "foxglove.Pose", "type": "object", "properties": {
        "position": {"title": "foxglove.Vector3", "type": "object", "properties": {
            "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}},
        "orientation": {"title": "foxglove.Quaternion", "type": "object", "properties": {
            "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"},
            "w": {"type": "number"}}}}})
}

fn numbers(description: &str) -> Value {
    json!({"type": "array", "items": {"type": "number"}, "description": description})
}

pub fn joint_state() -> Value {
    json!({"title": "spinesweep.JointState", "type": "object",
        "description": "Joint positions of the arm (sensor_msgs/JointState layout); empty velocity or effort: not measured",
        "properties": {
            "timestamp": time(),
            "name": {"type": "array", "items": {"type": "string"}},
            "position": numbers("rad"),
            "velocity": numbers("rad/s"),
            "effort": numbers("N·m")}})
}

pub fn pose_in_frame() -> Value {
    json!({"title": "foxglove.PoseInFrame", "type": "object",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "properties": {
            "timestamp": time(),
            "frame_id": {"type": "string"},
            "pose": pose()}})
}

fn vector3(description: &str) -> Value {
    json!({"title": "foxglove.Vector3", "type": "object", "description": description,
        "properties": {
            "x": {"type": ["number", "null"]}, "y": {"type": ["number", "null"]},
            "z": {"type": ["number", "null"]}}})
}

pub fn contact_wrench() -> Value {
    json!({"title": "spinesweep.ContactWrench", "type": "object",
        "description": "The force/torque sensor's whole reading in its own frame (as the sensor gives it, before the controller's zeroing in the air), and the controller's estimate of the contact force along the probe's axis",
        "properties": {
            "timestamp": time(),
            "frame_id": {"type": "string", "description": "the sensor's frame"},
            "force": vector3("N, sensor frame"),
            "torque": vector3("N·m, sensor frame"),
            "force_normal_n": {"type": ["number", "null"], "description": "estimated contact force along the probe's axis, N"}}})
}

pub fn setpoint() -> Value {
    json!({"title": "spinesweep.Setpoint", "type": "object",
        "description": "The controller's contact-force reference",
        "properties": {
            "timestamp": time(),
            "force_ref_n": {"type": ["number", "null"], "description": "N"}}})
}

pub fn guidance_state() -> Value {
    json!({"title": "spinesweep.GuidanceState", "type": "object",
        "description": "Scan phase and the guidance's filtered lateral offset of the spinous process",
        "properties": {
            "timestamp": time(),
            "activity": {"type": "string", "enum": ["idle", "transit", "zeroing", "approach", "settle", "sweep", "lift", "safe", "demonstrate"]},
            "lateral_offset_m": {"type": ["number", "null"]},
            "progress": {"type": ["number", "null"], "minimum": 0, "maximum": 1},
            "eta_s": {"type": ["number", "null"]},
            "fault_code": {"type": "integer", "description": "0: no fault"}}})
}

pub fn control_tick() -> Value {
    json!({"title": "spinesweep.ControlTick", "type": "object",
        "description": "One control tick: its number, the controller update's compute time, and samples the control thread could not publish",
        "properties": {
            "timestamp": time(),
            "seq": {"type": "integer"},
            "update_us": {"type": ["number", "null"]},
            "dropped": {"type": "integer"}}})
}

pub fn compressed_image() -> Value {
    json!({"title": "foxglove.CompressedImage", "type": "object",
        "description": "A compressed image",
        "properties": {
            "timestamp": time(),
            "frame_id": {"type": "string", "description": "Frame of reference for the image"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
            "format": {"type": "string", "description": "Image format"}}})
}

pub fn ultrasound_frame() -> Value {
    json!({"title": "spinesweep.UltrasoundFrame", "type": "object",
        "description": "Where an ultrasound frame was taken (probe pose in the base frame) and what the spinous-process detector found",
        "properties": {
            "timestamp": time(),
            "frame_id": {"type": "string"},
            "index": {"type": "integer"},
            "pose": pose(),
            "offset_m": {"type": ["number", "null"]},
            "confident": {"type": "boolean"}}})
}
