"""Every file of the session contract, read and written in one place (CONVENTIONS.md; the fields'
frames and units are documented in docs/).

| file | read | written |
|---|---|---|
| session.json, color/, depth/ | ``Session.load``, ``Session.read_depth_m``, ``read_color`` | ``SessionWriter``, ``open_writer``, ``staged_output`` |
| recon/trajectory.json | ``load_trajectory``, ``unfused_indices``, ``tracking_flags``, ``load_pose_covariances`` | recon (``core.io`` writers) |
| gt/object.json | ``load_object`` | gt object |
| gt/parts/NAME.json | ``load_parts`` | gt part |
| gt/labels/NAME.json, gt/masks/NAME/ | ``load_labels``, ``mask_path``, ``read_mask`` | gt labels |
| gt/review.json | ``load_review`` (``load_labels`` applies it) | ``write_review`` (gt review) |
| predictions JSON (eval/predictions.json, --predictions) | ``read_predictions`` | ``write_predictions`` |
| reference and part meshes | ``load_mesh`` | capture synth |

Every reader validates what it returns and raises a ToolkitError (or SessionError) naming the file
and the field; no other module parses these files.
"""
from .gt import (check_name, frame_positions, load_labels, load_mesh, load_object, load_parts, load_pose_covariances,
                 load_trajectory, mask_path, part_size_m, read_mask, recon_scene, rel_or_abs, resolve, tracking_flags,
                 unfused_indices)
from .review import apply_review, load_review, review_path, write_review
from .predictions import check_against_labels, predictions_doc, read_predictions, write_predictions
from .session import (FORMAT, VERSION, Session, SessionWriter, finish, new_session_data, open_writer,
                      staged_output)

__all__ = ["FORMAT", "VERSION", "Session", "SessionWriter", "apply_review", "check_against_labels", "check_name", "finish",
           "frame_positions", "load_labels", "load_mesh", "load_object", "load_parts", "load_pose_covariances", "load_review", "load_trajectory",
           "mask_path",
           "new_session_data", "open_writer", "part_size_m", "predictions_doc", "read_mask", "read_predictions", "recon_scene",
           "rel_or_abs", "resolve", "review_path", "staged_output", "tracking_flags", "unfused_indices",
           "write_predictions", "write_review"]
