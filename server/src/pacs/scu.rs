//! A C-STORE service class user over dicom-rs's upper layer (`dicom-ul`): one association for a
//! batch of instances, one presentation context per SOP class proposing Explicit and Implicit VR
//! Little Endian, each data set encoded in the syntax the PACS accepted; the C-STORE-RSP status of
//! every instance checked (PS3.7 9.1.1 and 9.3.1, status codes PS3.4 B.2.3).
//!
//! Blocking, with timeouts on connect, read and write: it runs on the PACS thread only.
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::{entries, TransferSyntaxIndex, TransferSyntaxRegistry};
use dicom_ul::association::client::ClientAssociationOptions;
use dicom_ul::association::CloseSocket;
use dicom_ul::pdu::{PDataValue, PDataValueType, PresentationContextResultReason};
use dicom_ul::{ClientAssociation, Pdu};
use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

/// Where to store.
#[derive(Clone)]
pub struct StoreTarget {
    /// `host:port`.
    pub address: String,
    pub called_ae_title: String,
    pub calling_ae_title: String,
    pub timeout: Duration,
    /// DICOM TLS: the client configuration and the name the PACS's certificate must carry.
    pub tls: Option<(Arc<rustls::ClientConfig>, String)>,
}

/// One instance to store: its data set without the file meta group.
#[derive(Debug, Clone)]
pub struct StoreItem {
    pub sop_class_uid: String,
    pub sop_instance_uid: String,
    pub dataset: InMemDicomObject,
}

/// Why a store did not succeed: worth retrying (the network, a busy or absent PACS, a refusal
/// the PACS says is transient) or not (the PACS refused the data; retrying sends the same).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Transient(String),
    #[error("{0}")]
    Permanent(String),
}

/// Stores every item in one association; `Ok` only when the PACS answered success (or a
/// warning: the instance is stored, possibly coerced) for each.
pub fn store_all(target: &StoreTarget, items: &[StoreItem]) -> Result<(), StoreError> {
    let mut opts = ClientAssociationOptions::new()
        .calling_ae_title(target.calling_ae_title.clone())
        .called_ae_title(target.called_ae_title.clone())
        .connection_timeout(target.timeout)
        .read_timeout(target.timeout)
        .write_timeout(target.timeout);
    let mut classes: Vec<&str> = items.iter().map(|i| i.sop_class_uid.as_str()).collect();
    classes.sort_unstable();
    classes.dedup();
    for class in classes {
        opts = opts.with_presentation_context(
            class.to_string(),
            vec![
                uids::EXPLICIT_VR_LITTLE_ENDIAN.to_string(),
                uids::IMPLICIT_VR_LITTLE_ENDIAN.to_string(),
            ],
        );
    }
    match &target.tls {
        None => {
            let scu = opts
                .establish(target.address.as_str())
                .map_err(association_error)?;
            store_on(scu, items)
        }
        Some((config, name)) => {
            let scu = opts
                .tls_config(config.clone())
                .server_name(name)
                .establish_tls(target.address.as_str())
                .map_err(association_error)?;
            store_on(scu, items)
        }
    }
}

fn association_error(e: dicom_ul::association::Error) -> StoreError {
    use dicom_ul::association::Error as E;
    match &e {
        // A rejection the PACS calls permanent (PS3.8 9.3.4: result 1) is a configuration
        // problem (AE titles, no accepted SOP class) that an operator fixes, then resends.
        E::Rejected { association_rj, .. }
            if association_rj.result == dicom_ul::pdu::AssociationRJResult::Permanent =>
        {
            StoreError::Permanent(format!("the PACS rejected the association: {e}"))
        }
        E::NoAcceptedPresentationContexts { .. } => StoreError::Permanent(
            "the PACS accepts none of the SOP classes (Secondary Capture, Comprehensive SR)".into(),
        ),
        _ => StoreError::Transient(format!("association: {}", error_chain(&e))),
    }
}

/// An error and its sources on one line (the PACS's log tells the operator what failed).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

fn store_on<S>(mut scu: ClientAssociation<S>, items: &[StoreItem]) -> Result<(), StoreError>
where
    S: std::io::Read + std::io::Write + CloseSocket,
{
    for (message_id, item) in (1u16..).zip(items) {
        if let Err(e) = store_one(&mut scu, item, message_id) {
            let _ = scu.abort();
            return Err(e);
        }
    }
    scu.release()
        .map_err(|e| StoreError::Transient(format!("releasing the association: {e}")))
}

fn store_one<S>(
    scu: &mut ClientAssociation<S>,
    item: &StoreItem,
    message_id: u16,
) -> Result<(), StoreError>
where
    S: std::io::Read + std::io::Write + CloseSocket,
{
    let pc = scu
        .presentation_contexts()
        .iter()
        .find(|pc| {
            pc.reason == PresentationContextResultReason::Acceptance
                && trim_uid(&pc.abstract_syntax) == item.sop_class_uid
        })
        .cloned()
        .ok_or_else(|| {
            StoreError::Permanent(format!(
                "the PACS did not accept SOP class {}",
                item.sop_class_uid
            ))
        })?;
    let ts = TransferSyntaxRegistry
        .get(trim_uid(&pc.transfer_syntax))
        .ok_or_else(|| {
            StoreError::Permanent(format!(
                "the PACS chose transfer syntax {}, which spinesweep cannot write",
                pc.transfer_syntax
            ))
        })?;
    let command = store_request(&item.sop_class_uid, &item.sop_instance_uid, message_id);
    let mut command_bytes = Vec::with_capacity(160);
    command
        .write_dataset_with_ts(
            &mut command_bytes,
            &entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
        )
        .map_err(|e| StoreError::Permanent(format!("encoding the C-STORE request: {e}")))?;
    let mut data = Vec::with_capacity(64 * 1024);
    item.dataset
        .write_dataset_with_ts(&mut data, ts)
        .map_err(|e| StoreError::Permanent(format!("encoding {}: {e}", item.sop_instance_uid)))?;
    let net = |e: dicom_ul::association::Error| {
        StoreError::Transient(format!(
            "sending {}: {}",
            item.sop_instance_uid,
            error_chain(&e)
        ))
    };
    scu.send(&Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: pc.id,
            value_type: PDataValueType::Command,
            is_last: true,
            data: command_bytes,
        }],
    })
    .map_err(net)?;
    {
        // Splits the data set into P-DATA-TF PDUs of the PACS's maximum length.
        let mut w = scu.send_pdata(pc.id);
        w.write_all(&data).map_err(|e| {
            StoreError::Transient(format!("sending {}: {e}", item.sop_instance_uid))
        })?;
    }
    let response = scu.receive().map_err(net)?;
    let Pdu::PData { data } = response else {
        return Err(StoreError::Transient(format!(
            "the PACS answered {} with an unexpected PDU",
            item.sop_instance_uid
        )));
    };
    let first = data
        .first()
        .ok_or_else(|| StoreError::Transient("the PACS answered with an empty P-DATA".into()))?;
    let rsp = InMemDicomObject::read_dataset_with_ts(
        first.data.as_slice(),
        &entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
    )
    .map_err(|e| StoreError::Transient(format!("reading the C-STORE response: {e}")))?;
    let status = rsp
        .element(tags::STATUS)
        .ok()
        .and_then(|e| e.to_int::<u16>().ok())
        .ok_or_else(|| StoreError::Transient("the C-STORE response has no status".into()))?;
    classify_status(status).map_err(|e| match e {
        StoreError::Transient(m) => {
            StoreError::Transient(format!("{}: {m}", item.sop_instance_uid))
        }
        StoreError::Permanent(m) => {
            StoreError::Permanent(format!("{}: {m}", item.sop_instance_uid))
        }
    })
}

/// A C-STORE-RSP status (PS3.4 B.2.3, PS3.7 C): success and warnings store the instance; `A7xx`
/// (out of resources) and `0xA700`-like refusals are worth a retry, data-set and class errors
/// are not.
pub fn classify_status(status: u16) -> Result<(), StoreError> {
    match status {
        0x0000 | 0x0001 | 0x0107 | 0x0116 | 0xB000..=0xBFFF => Ok(()),
        0xA700..=0xA7FF => Err(StoreError::Transient(format!(
            "the PACS is out of resources (status {status:04X}H)"
        ))),
        0x0211 | 0x0212 => Err(StoreError::Transient(format!(
            "the PACS could not process the request now (status {status:04X}H)"
        ))),
        0xA900..=0xA9FF => Err(StoreError::Permanent(format!(
            "the data set does not match the SOP class (status {status:04X}H)"
        ))),
        0xC000..=0xCFFF => Err(StoreError::Permanent(format!(
            "the PACS cannot understand the data set (status {status:04X}H)"
        ))),
        0x0122 => Err(StoreError::Permanent(
            "the PACS does not support the SOP class (status 0122H)".into(),
        )),
        0x0124 => Err(StoreError::Permanent(
            "the PACS refused the store: not authorized (status 0124H)".into(),
        )),
        other => Err(StoreError::Transient(format!(
            "the PACS failed to store the instance (status {other:04X}H)"
        ))),
    }
}

fn trim_uid(uid: &str) -> &str {
    uid.trim_end_matches(['\0', ' '])
}

/// The C-STORE-RQ command set (PS3.7 9.3.1.1); the group length is computed by dicom-object.
fn store_request(sop_class_uid: &str, sop_instance_uid: &str, message_id: u16) -> InMemDicomObject {
    let us = |tag, v: u16| DataElement::new(tag, VR::US, PrimitiveValue::from(v));
    InMemDicomObject::command_from_element_iter([
        DataElement::new(
            tags::AFFECTED_SOP_CLASS_UID,
            VR::UI,
            PrimitiveValue::from(sop_class_uid),
        ),
        us(tags::COMMAND_FIELD, 0x0001),
        us(tags::MESSAGE_ID, message_id),
        us(tags::PRIORITY, 0x0000),
        // Anything but 0101H: a data set follows.
        us(tags::COMMAND_DATA_SET_TYPE, 0x0000),
        DataElement::new(
            tags::AFFECTED_SOP_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(sop_instance_uid),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statuses_are_success_warning_retry_or_final() {
        assert_eq!(classify_status(0x0000), Ok(()));
        assert_eq!(classify_status(0xB000), Ok(()), "coercion is a warning");
        assert!(matches!(
            classify_status(0xA700),
            Err(StoreError::Transient(_))
        ));
        assert!(matches!(
            classify_status(0xA900),
            Err(StoreError::Permanent(_))
        ));
        assert!(matches!(
            classify_status(0xC001),
            Err(StoreError::Permanent(_))
        ));
        assert!(matches!(
            classify_status(0x0110),
            Err(StoreError::Transient(_))
        ));
    }

    #[test]
    fn the_command_set_has_its_group_length_and_fields() {
        let cmd = store_request("1.2.840.10008.5.1.4.1.1.7", "2.25.1", 7);
        let mut bytes = Vec::new();
        cmd.write_dataset_with_ts(&mut bytes, &entries::IMPLICIT_VR_LITTLE_ENDIAN.erased())
            .expect("encodes");
        let back = InMemDicomObject::read_dataset_with_ts(
            bytes.as_slice(),
            &entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
        )
        .expect("decodes");
        let len = back
            .element(tags::COMMAND_GROUP_LENGTH)
            .expect("group length")
            .to_int::<u32>()
            .expect("UL");
        // The group length counts every byte after its own element (12 bytes in implicit VR).
        assert_eq!(len as usize, bytes.len() - 12);
        let field = back.element(tags::COMMAND_FIELD).expect("field");
        assert_eq!(field.to_int::<u16>().expect("US"), 1);
        let id = back.element(tags::MESSAGE_ID).expect("id");
        assert_eq!(id.to_int::<u16>().expect("US"), 7);
    }
}
